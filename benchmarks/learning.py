"""
Learning benchmark: EPR against SB3 SAC (and SAC + rl-zoo3's HistoryWrapper) on Pendulum-v1 and PendulumNoVel-v1.

Every run is evaluated with the shared protocol (:class:`benchmarks.protocol.EvalProtocol`: SB3's EvalCallback,
deterministic, every ``--eval-freq`` steps over ``--eval-episodes`` episodes). Finished runs are stored in the JSON
file (:class:`benchmarks.protocol.RunResult` records) and not recomputed (delete the file to start over).

    python -m benchmarks.learning                      # the full grid: 20k steps, 3 seeds
    python -m benchmarks.learning --runs pendulum/epr_joint pendulum/sac --seeds 0   # a subset

It prints a table (mean and std over seeds of the last evaluation, and of the best) and writes
``benchmarks/results/learning.json`` and ``benchmarks/results/learning.png`` (IQM over seeds, 95% CI).
"""

import argparse
import pathlib
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import rl_zoo3.import_envs  # noqa: F401  (registers PendulumNoVel-v1)
import torch as th
from rl_zoo3.wrappers import HistoryWrapper
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_util import make_vec_env

from benchmarks.protocol import (
    EvalProtocol,
    RunResult,
    group_runs,
    load_results,
    plot_curves,
    print_table,
    save_results,
    seed_statistics,
)
from sb3_epr import EPR

RESULTS = pathlib.Path(__file__).parent / "results"
WIDTHS = [256, 256]


def sac(env: Any, seed: int) -> BaseAlgorithm:
    return SAC("MlpPolicy", env, seed=seed, learning_starts=1000, policy_kwargs=dict(net_arch=WIDTHS))


def epr(history_length: int, critic_trains_encoder: bool, compile_update: bool = False) -> Callable[[Any, int], BaseAlgorithm]:
    def make(env: Any, seed: int) -> BaseAlgorithm:
        return EPR(
            "MlpPolicy",
            env,
            seed=seed,
            history_length=history_length,
            critic_trains_encoder=critic_trains_encoder,
            compile_update=compile_update,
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
    # compile_update=True: the same runs with the compiled gradient step (issue 13's "same returns as eager")
    "pendulum/epr_joint_compiled": ("Pendulum-v1", None, epr(1, True, compile_update=True)),
    "novel/epr_L4_joint_compiled": ("PendulumNoVel-v1", None, epr(4, True, compile_update=True)),
    "novel/sac": ("PendulumNoVel-v1", None, sac),
    "novel/sac_history4": ("PendulumNoVel-v1", history_wrapper, sac),
}


def run_one(name: str, seed: int, steps: int, protocol: EvalProtocol) -> RunResult:
    """
    Train one run, evaluated along the way with ``protocol`` (SB3's EvalCallback).

    :param name: key of :data:`RUNS`
    :param seed: seed of the algorithm and of the training env (the eval env gets ``10_000 + seed``)
    :param steps: env steps
    :param protocol: the evaluation protocol
    :return: the run (``config`` is left to the caller)
    """
    env_id, wrapper, factory = RUNS[name]
    env = make_vec_env(env_id, n_envs=1, seed=seed, wrapper_class=wrapper)
    eval_env = make_vec_env(env_id, n_envs=1, seed=10_000 + seed, wrapper_class=wrapper)
    model = factory(env, seed)
    callback = protocol.callback(eval_env)
    start = time.perf_counter()
    model.learn(steps, callback=callback)
    wall = time.perf_counter() - start
    return RunResult.from_callback(callback, algo=name, env=env_id, seed=seed, wall_s=wall)


def summarize(results: dict[str, RunResult], runs: list[str]) -> list[dict[str, Any]]:
    """
    :param results: finished runs, keyed ``name@seed``
    :param runs: the run names, in table order
    :return: one row per run name (:func:`~benchmarks.protocol.seed_statistics`)
    """
    groups = group_runs(results.values())
    return [{"run": name, **seed_statistics(groups[name])} for name in runs if name in groups]


def plot(results: dict[str, RunResult], path: pathlib.Path) -> None:
    """
    The learning curves (IQM over seeds, 95% CI), one panel per env.

    :param results: the runs
    :param path: the PNG file
    """
    panels: dict[str, dict[str, list[RunResult]]] = {}
    for name, runs in sorted(group_runs(results.values()).items()):
        panels.setdefault(runs[0].env, {})[name.split("/")[1]] = runs
    plot_curves(dict(sorted(panels.items())), path)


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
    results, _ = load_results(args.out)
    for path in args.merge:
        results.update(load_results(path)[0])
    protocol = EvalProtocol(args.eval_freq, args.eval_episodes)
    config = {"steps": args.steps, "eval_freq": args.eval_freq, "eval_episodes": args.eval_episodes}
    for name in args.runs:
        for seed in args.seeds:
            key = f"{name}@{seed}"
            if key in results and results[key].config == config:
                continue
            print(f"running {key} ...", flush=True)
            results[key] = run_one(name, seed, args.steps, protocol)
            results[key].config = config
            save_results(args.out, results, summarize(results, list(RUNS)))
    rows = summarize(results, list(RUNS))
    save_results(args.out, results, rows)
    columns = ["run", "seeds", "final_mean", "final_std", "score_mean", "best_mean", "mean_over_evals", "wall_s_mean"]
    print_table(rows, columns, "last evaluation, score (mean of the last 4), best one and mean of all, over seeds")
    if results:
        plot(results, args.out.with_suffix(".png"))
        print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
