"""
Rendering speed of the pixel envs of ``sb3_epr.wrappers.pixels`` on this machine.

For each env (84x84 by default), with ``fast_render`` on (default: no multisampling/shadows/reflections) and off,
with random actions:

- ``render_fps``: frames per second of ``env.render()`` alone (offscreen, fixed camera)
- ``step_fps_state`` / ``step_fps_pixels``: env steps per second of the state-based env (no rendering)
  and of the pixel env (one render per step, plus the image/goal wrappers)
- ``render_fraction``: ``1 - t_state / t_pixels``, the fraction of the stepping wall time spent on rendering

Usage::

    MUJOCO_GL=egl python -m benchmarks.render_speed [--steps 300] [--size 84] [--out benchmarks/results/render_speed.json]
"""

import os
import pathlib
import platform
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym

from benchmarks.protocol import arguments, print_table, write_json
from sb3_epr.wrappers import register_envs


def _time_steps(env: gym.Env, n_steps: int, seed: int = 0) -> float:
    env.reset(seed=seed)
    env.action_space.seed(seed)
    start = time.perf_counter()
    for _ in range(n_steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return time.perf_counter() - start


def _time_render(env: gym.Env, n_frames: int) -> float:
    env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(n_frames):
        env.render()
    return time.perf_counter() - start


def _make_state_fetch(size: int) -> gym.Env:
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make("FetchReach-v4")


def _make_state_metaworld(size: int) -> gym.Env:
    import metaworld  # noqa: F401

    return gym.make("Meta-World/MT1", env_name="reach-v3", disable_env_checker=True)


BENCHMARKS: dict[str, Callable[[int], gym.Env]] = {
    "FetchReachPixels-v4": _make_state_fetch,
    "MetaWorldReachPixels-v3": _make_state_metaworld,
}


def run(n_steps: int, size: int) -> list[dict[str, Any]]:
    """
    :param n_steps: Number of steps/frames per measurement
    :param size: Image width and height
    :return: One result dict per env
    """
    register_envs(include_zoo=False)
    results = []
    for env_id, make_state_env in BENCHMARKS.items():
        for fast_render in (True, False):
            pixel_env = gym.make(env_id, width=size, height=size, fast_render=fast_render)
            state_env = make_state_env(size)
            # warm-up (context creation, first frames)
            _time_steps(pixel_env, 10)
            _time_steps(state_env, 10)
            t_render = _time_render(pixel_env, n_steps)
            t_state = _time_steps(state_env, n_steps)
            t_pixels = _time_steps(pixel_env, n_steps)
            results.append(
                {
                    "env_id": env_id,
                    "fast_render": fast_render,
                    "size": size,
                    "n_steps": n_steps,
                    "render_fps": n_steps / t_render,
                    "step_fps_state": n_steps / t_state,
                    "step_fps_pixels": n_steps / t_pixels,
                    "render_fraction": max(0.0, 1.0 - t_state / t_pixels),
                }
            )
            pixel_env.close()
            state_env.close()
    return results


def main() -> None:
    parser = arguments(__doc__, steps=300, out=pathlib.Path(__file__).parent / "results" / "render_speed.json")
    parser.add_argument("--size", type=int, default=84, help="Image width and height")
    args = parser.parse_args()

    results = run(args.steps, args.size)
    columns = ["env_id", "fast_render", "size", "render_fps", "step_fps_state", "step_fps_pixels", "render_fraction"]
    print_table(results, columns, formats={"render_fraction": ".1%"})
    payload = {
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count()},
        "mujoco_gl": os.environ.get("MUJOCO_GL"),
        "results": results,
    }
    write_json(args.out, payload)
    print(f"Saved to {args.out}")


if __name__ == "__main__":
    main()
