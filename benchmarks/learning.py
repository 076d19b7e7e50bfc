"""
Learning benchmark: EPR against SB3 SAC (and SAC + rl-zoo3's HistoryWrapper) on Pendulum-v1 and PendulumNoVel-v1.

Every run is evaluated deterministically every ``--eval-freq`` steps over ``--eval-episodes`` episodes with SB3's
EvalCallback. Finished runs are stored in the JSON file and not recomputed (delete the file to start over).

    python benchmarks/learning.py                      # the full grid: 20k steps, 3 seeds
    python benchmarks/learning.py --runs epr_joint sac --seeds 0   # a subset

It prints a table (mean and std over seeds of the last evaluation, and of the best) and writes
``benchmarks/results/learning.json`` and ``benchmarks/results/learning.png``.
"""

import argparse
import json
import pathlib
import tempfile
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import rl_zoo3.import_envs  # noqa: F401  (registers PendulumNoVel-v1)
import torch as th
from rl_zoo3.wrappers import HistoryWrapper
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_epr import EPR

RESULTS = pathlib.Path(__file__).parent / "results"
WIDTHS = [256, 256]


def sac(env: Any, seed: int) -> BaseAlgorithm:
    return SAC("MlpPolicy", env, seed=seed, learning_starts=1000, policy_kwargs=dict(net_arch=WIDTHS))


def epr(history_length: int, critic_trains_encoder: bool) -> Callable[[Any, int], BaseAlgorithm]:
    def make(env: Any, seed: int) -> BaseAlgorithm:
        return EPR(
            "MlpPolicy",
            env,
            seed=seed,
            history_length=history_length,
            critic_trains_encoder=critic_trains_encoder,
        )

    return make


def history_wrapper(env: gym.Env) -> gym.Env:
    return HistoryWrapper(env, horizon=4)


# name -> (env id, env wrapper, algorithm factory)
RUNS: dict[str, tuple[str, Callable[[gym.Env], gym.Env] | None, Callable[[Any, int], BaseAlgorithm]]] = {
    "pendulum/epr_joint": ("Pendulum-v1", None, epr(1, True)),
    "pendulum/epr_detached": ("Pendulum-v1", None, epr(1, False)),
    "pendulum/sac": ("Pendulum-v1", None, sac),
    "novel/epr_L4_joint": ("PendulumNoVel-v1", None, epr(4, True)),
    "novel/sac": ("PendulumNoVel-v1", None, sac),
    "novel/sac_history4": ("PendulumNoVel-v1", history_wrapper, sac),
}


def deterministic_eval(eval_env: Any, eval_freq: int, eval_episodes: int, **kwargs: Any) -> EvalCallback:
    """The evaluation protocol of every learning benchmark: SB3's EvalCallback, deterministic, no printing."""
    return EvalCallback(
        eval_env,
        eval_freq=eval_freq,
        n_eval_episodes=eval_episodes,
        deterministic=True,
        verbose=0,
        log_path=tempfile.mkdtemp(),
        **kwargs,
    )


def curve_of(callback: EvalCallback) -> dict[str, list]:
    """The evaluation curve an EvalCallback recorded: steps and the mean return of each evaluation."""
    returns = np.asarray(callback.evaluations_results).mean(axis=1)
    return {
        "timesteps": [int(t) for t in callback.evaluations_timesteps],
        "mean_returns": [float(r) for r in returns],
    }


def final_statistics(done: list[dict[str, Any]]) -> dict[str, float]:
    """Mean/std over seeds of the last evaluation, mean of the best one, mean wall time."""
    last = np.array([r["mean_returns"][-1] for r in done])
    best = np.array([max(r["mean_returns"]) for r in done])
    return {
        "final_mean": float(last.mean()),
        "final_std": float(last.std()),
        "best_mean": float(best.mean()),
        "wall_s_mean": float(np.mean([r["wall_s"] for r in done])),
    }


def run_one(name: str, seed: int, steps: int, eval_freq: int, eval_episodes: int) -> dict[str, Any]:
    env_id, wrapper, factory = RUNS[name]
    env = make_vec_env(env_id, n_envs=1, seed=seed, wrapper_class=wrapper)
    eval_env = make_vec_env(env_id, n_envs=1, seed=10_000 + seed, wrapper_class=wrapper)
    model = factory(env, seed)
    callback = deterministic_eval(eval_env, eval_freq, eval_episodes)
    start = time.perf_counter()
    model.learn(steps, callback=callback)
    wall = time.perf_counter() - start
    return {"run": name, "env": env_id, "seed": seed, **curve_of(callback), "wall_s": wall}


def summarize(results: dict[str, dict[str, Any]], runs: list[str]) -> list[dict[str, Any]]:
    rows = []
    for name in runs:
        done = [r for key, r in results.items() if key.split("@")[0] == name]
        if not done:
            continue
        area = np.array([np.mean(r["mean_returns"]) for r in done])  # mean over the evaluations: learning speed
        rows.append(
            {
                "run": name,
                "seeds": len(done),
                **final_statistics(done),
                "mean_over_evals": float(area.mean()),
            }
        )
    return rows


def plot(results: dict[str, dict[str, Any]], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({r["env"] for r in results.values()})
    fig, axes = plt.subplots(1, len(envs), figsize=(6 * len(envs), 4), squeeze=False)
    for ax, env_id in zip(axes[0], envs, strict=True):
        names = sorted({r["run"] for r in results.values() if r["env"] == env_id})
        for name in names:
            runs = [r for r in results.values() if r["run"] == name]
            length = min(len(r["mean_returns"]) for r in runs)
            curves = np.array([r["mean_returns"][:length] for r in runs])
            steps = runs[0]["timesteps"][:length]
            ax.plot(steps, curves.mean(0), label=f"{name.split('/')[1]} ({len(runs)} seeds)")
            ax.fill_between(steps, curves.min(0), curves.max(0), alpha=0.2)
        ax.set_title(env_id)
        ax.set_xlabel("env steps")
        ax.set_ylabel("mean deterministic return")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", nargs="*", default=list(RUNS), help=f"among {list(RUNS)}")
    parser.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--eval-freq", type=int, default=2_000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS / "learning.json")
    parser.add_argument("--merge", nargs="*", type=pathlib.Path, default=[], help="add the runs of these result files")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, Any]] = json.loads(args.out.read_text())["runs"] if args.out.exists() else {}
    for path in args.merge:
        results.update(json.loads(path.read_text())["runs"])
    config = {"steps": args.steps, "eval_freq": args.eval_freq, "eval_episodes": args.eval_episodes}
    for name in args.runs:
        for seed in args.seeds:
            key = f"{name}@{seed}"
            if key in results and results[key].get("config") == config:
                continue
            print(f"running {key} ...", flush=True)
            results[key] = {**run_one(name, seed, args.steps, args.eval_freq, args.eval_episodes), "config": config}
            rows = summarize(results, list(RUNS))
            args.out.write_text(json.dumps({"summary": rows, "runs": results}, indent=1))
    rows = summarize(results, list(RUNS))
    args.out.write_text(json.dumps({"summary": rows, "runs": results}, indent=1))
    print(
        f"\n{'run':28s} {'seeds':>5s} {'final mean':>11s} {'final std':>10s} {'best mean':>10s} {'mean of evals':>14s}"
        f" {'wall s':>8s}"
    )
    for row in rows:
        print(
            f"{row['run']:28s} {row['seeds']:5d} {row['final_mean']:11.1f} {row['final_std']:10.1f} "
            f"{row['best_mean']:10.1f} {row['mean_over_evals']:14.1f} {row['wall_s_mean']:8.0f}"
        )
    if results:
        plot(results, args.out.with_suffix(".png"))
        print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
