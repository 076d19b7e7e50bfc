"""
Image EPR on a CPU: the memory of the replay buffer, and the share of the wall time spent rendering.

**Memory** (``--part memory``): a replay buffer of 84x84x3 uint8 frames, EPR's HistoryReplayBuffer at L = 1 and
L = 4 against SB3's ReplayBuffer (with and without a 4-frame stack, the usual way to give SB3's SAC a history of
images). For each buffer it allocates the real buffer and reports:

- ``allocated_bytes``: the ``nbytes`` of every numpy array the buffer holds (observations, next observations,
  actions, rewards, dones, ...), i.e. what it uses once full;
- for the buffers marked ``fill``: the buffer is then filled with ``--size`` synthetic steps (episodes of
  ``--episode-length`` steps, so that the final observations that ``optimize_memory_usage=True`` keeps aside are
  counted too), and ``final_obs_bytes`` (those kept-aside frames) and ``rss_growth_bytes`` (growth of the process's
  resident memory, read from ``/proc/self/status``) are reported;
- for the history buffers, the shape and dtype of a sampled window batch (the L frames of a window are gathered
  at sample time, as uint8).

**Render fraction** (``--part render``): a short EPR run with ``CnnPolicy`` (SB3's NatureCNN on every frame of the
window, weights shared) on ``FetchReachPixelsImage-v4`` at 84x84, ``history_length=4``, ``batch_size=32`` (one
thread). The env's ``render()`` and the whole pixel env (``reset``/``step``: physics, rendering and wrappers) are
timed from inside, and compared to the wall time of ``learn()``, separately for the random warm-up
(``learning_starts`` steps, no updates) and for the training phase (one gradient step per env step).

Usage::

    MUJOCO_GL=egl python -m benchmarks.image_buffer_memory [--part all|memory|render] [--size 100000] [--image 84]

It prints the tables and writes ``benchmarks/results/image_buffer_memory.json`` (a part that is not run keeps its
previous results).
"""

import argparse
import functools
import gc
import json
import os
import pathlib
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from benchmarks.protocol import arguments, print_table, write_json
from sb3_epr import EPR
from sb3_epr.common.buffers import HistoryReplayBuffer

RESULTS = pathlib.Path(__file__).parent / "results"
GB = 1e9


def rss_bytes() -> int:
    """Resident memory of this process, in bytes."""
    for line in pathlib.Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def array_bytes(buffer: Any) -> int:
    """Sum of the ``nbytes`` of the numpy arrays held by the buffer (directly or in a dict of arrays)."""
    total = 0
    for value in vars(buffer).values():
        if isinstance(value, np.ndarray):
            total += value.nbytes
        elif isinstance(value, dict):
            total += sum(v.nbytes for v in value.values() if isinstance(v, np.ndarray))
    return total


def final_obs_bytes(buffer: Any) -> int:
    """Bytes of the final observations kept aside by a HistoryReplayBuffer with ``optimize_memory_usage=True``."""
    store = getattr(buffer, "_final_observations", {})
    return sum(array.nbytes for obs in store.values() for array in obs.values())


def fill(buffer: Any, size: int, frame_shape: tuple[int, ...], episode_length: int) -> float:
    """
    Add ``size`` steps of synthetic frames (a different frame each step) to ``buffer``.

    :return: the wall time in seconds
    """
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(episode_length + 1, 1, *frame_shape), dtype=np.uint8)
    action = np.zeros((1, 4), dtype=np.float32)
    start = time.perf_counter()
    for t in range(size):
        k = t % episode_length
        done = k == episode_length - 1
        infos = [{"TimeLimit.truncated": done}]
        buffer.add(frames[k], frames[k + 1], action, np.zeros(1, np.float32), np.array([done]), infos)
    return time.perf_counter() - start


def memory_part(args: argparse.Namespace) -> dict[str, Any]:
    """Allocate (and fill) the buffers; print the table; return the results."""
    frame_shape = (3, args.image, args.image)
    image_space = spaces.Box(0, 255, frame_shape, np.uint8)
    stacked_space = spaces.Box(0, 255, (12, args.image, args.image), np.uint8)
    action_space = spaces.Box(-1, 1, (4,), np.float32)

    def history(length: int, optimize: bool) -> Callable[[], Any]:
        return lambda: HistoryReplayBuffer(
            args.size, image_space, action_space, "cpu", optimize_memory_usage=optimize, history_length=length
        )

    def sb3(space: spaces.Box, optimize: bool) -> Callable[[], Any]:
        # SB3 refuses optimize_memory_usage together with handle_timeout_termination
        return lambda: ReplayBuffer(
            args.size, space, action_space, "cpu", optimize_memory_usage=optimize, handle_timeout_termination=not optimize
        )

    # name -> (factory, fill it?)
    cases: dict[str, tuple[Callable[[], Any], bool]] = {
        "HistoryReplayBuffer L=1 optimize_memory_usage=True": (history(1, True), True),
        "HistoryReplayBuffer L=4 optimize_memory_usage=True": (history(4, True), True),
        "HistoryReplayBuffer L=4 optimize_memory_usage=False": (history(4, False), False),
        "SB3 ReplayBuffer optimize_memory_usage=True": (sb3(image_space, True), True),
        "SB3 ReplayBuffer optimize_memory_usage=False": (sb3(image_space, False), False),
        "SB3 ReplayBuffer + 4-frame stack, optimize=True": (sb3(stacked_space, True), False),
    }
    rows = []
    for name, (factory, do_fill) in cases.items():
        gc.collect()
        rss_before = rss_bytes()
        buffer = factory()
        row: dict[str, Any] = {"buffer": name, "allocated_bytes": array_bytes(buffer)}
        if do_fill:
            row["fill_s"] = fill(buffer, args.size, frame_shape, args.episode_length)
            row["final_obs_bytes"] = final_obs_bytes(buffer)
            row["rss_growth_bytes"] = rss_bytes() - rss_before
            if isinstance(buffer, HistoryReplayBuffer):
                batch = buffer.sample(256)
                window = batch.observations
                assert isinstance(window, th.Tensor), "image observations are sampled as one tensor"
                row["sampled_window"] = f"{tuple(window.shape)} {window.dtype}"
                del batch
        rows.append(row)
        del buffer

    config = {"size": args.size, "image": args.image, "episode_length": args.episode_length}
    print(f"{args.size} steps of 3x{args.image}x{args.image} uint8 frames (target for EPR: <= 2.2 GB, same at L=4 as at L=1)")
    print(f"{'buffer':52s} {'allocated GB':>12s} {'final obs GB':>12s} {'RSS growth GB':>13s}  sampled window (B, L, C, H, W)")
    for row in rows:
        final = f"{row['final_obs_bytes'] / GB:12.3f}" if "final_obs_bytes" in row else f"{'-':>12s}"
        rss = f"{row['rss_growth_bytes'] / GB:13.3f}" if "rss_growth_bytes" in row else f"{'-':>13s}"
        print(f"{row['buffer']:52s} {row['allocated_bytes'] / GB:12.3f} {final} {rss}  {row.get('sampled_window', '')}")
    return {"config": config, "target_bytes": 2.2 * GB, "results": rows}


class Timers:
    """Seconds spent inside the timed functions, by name."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def wrap(self, name: str, function: Callable[..., Any]) -> Callable[..., Any]:
        self.seconds.setdefault(name, 0.0)

        @functools.wraps(function)
        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - start

        return timed


def render_part(args: argparse.Namespace) -> dict[str, Any]:
    """Time rendering and the pixel env inside a short CnnPolicy EPR run; print the table; return the results."""
    env = gym.make("FetchReachPixelsImage-v4", width=args.image, height=args.image)
    timers = Timers()
    pixel_env = env.unwrapped  # the PixelGoalEnv; its simulator env renders the frames
    base = pixel_env.base_env  # type: ignore[attr-defined]
    base.render = timers.wrap("render", base.render)  # called by AddRenderObservation at every reset/step
    pixel_env.step = timers.wrap("env", pixel_env.step)  # type: ignore[method-assign]
    pixel_env.reset = timers.wrap("env", pixel_env.reset)  # type: ignore[method-assign]
    config = dict(history_length=4, batch_size=args.render_batch_size, learning_starts=args.render_warmup, buffer_size=10_000)
    model = EPR("CnnPolicy", env, seed=0, **config)  # type: ignore[arg-type]
    rows = []
    for phase, steps in (("warm-up (random actions)", args.render_warmup), ("training (1 update/step)", args.render_train)):
        for key in timers.seconds:
            timers.seconds[key] = 0.0
        start = time.perf_counter()
        model.learn(steps, reset_num_timesteps=False)
        wall = time.perf_counter() - start
        rows.append(
            {
                "phase": phase,
                "steps": steps,
                "wall_s": wall,
                "env_s": timers.seconds["env"],
                "render_s": timers.seconds["render"],
                "render_fraction": timers.seconds["render"] / wall,
                "env_fraction": timers.seconds["env"] / wall,
            }
        )
    print(
        f"\nEPR CnnPolicy (NatureCNN) on FetchReachPixelsImage-v4 {args.image}x{args.image}, "
        f"history_length=4, batch_size={args.render_batch_size}, 1 torch thread"
    )
    formats = {"env_s": ".2f", "render_s": ".2f", "render_fraction": ".2%", "env_fraction": ".2%"}
    print_table(rows, ["phase", "steps", "wall_s", "env_s", "render_s", "render_fraction", "env_fraction"], formats=formats)
    return {"config": {"env_id": "FetchReachPixelsImage-v4", "image": args.image, **config}, "results": rows}


def main() -> None:
    parser = arguments(__doc__, out=RESULTS / "image_buffer_memory.json")
    parser.add_argument("--part", choices=["all", "memory", "render"], default="all")
    parser.add_argument("--size", type=int, default=100_000, help="buffer size (steps)")
    parser.add_argument("--image", type=int, default=84, help="image side (frames are 3 x image x image uint8)")
    parser.add_argument("--episode-length", type=int, default=50, help="steps per synthetic episode (FetchReach: 50)")
    parser.add_argument("--render-warmup", type=int, default=100, help="random warm-up steps of the render run")
    parser.add_argument("--render-train", type=int, default=100, help="training steps (updates) of the render run")
    parser.add_argument("--render-batch-size", type=int, default=32)
    args = parser.parse_args()
    th.set_num_threads(1)
    results: dict[str, Any] = json.loads(args.out.read_text()) if args.out.exists() else {}
    if args.part in ("all", "memory"):
        results["memory"] = memory_part(args)
    if args.part in ("all", "render"):
        results["render_fraction"] = render_part(args)
    write_json(args.out, results)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
