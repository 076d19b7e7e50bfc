"""
Learning benchmark on a MuJoCo POMDP: EPR with a history window against SB3 SAC on ``HopperNoVel-v5``
(Hopper-v5 with the velocities masked out, see :mod:`sb3_epr.wrappers.pomdp`).

Every run is evaluated with the shared protocol (:class:`benchmarks.protocol.EvalProtocol`: SB3's EvalCallback,
deterministic, every ``--eval-freq`` steps over ``--eval-episodes`` episodes; EPR's ``predict`` carries the history
window as its state, so EvalCallback works unchanged).
Finished runs are stored in the JSON file and not recomputed, so a later call can add seeds
(delete the file, or change ``--steps``/``--eval-*``, to start over). A run in progress is checkpointed after each
evaluation (model, replay buffer and curve, in ``--checkpoint-dir``): a killed run resumes from its last evaluation
(with a fresh env episode), and its curve so far is listed under ``partial`` in the JSON file.

    python -m benchmarks.pomdp_learning --seeds 0          # one seed of every run (EPR L=4 and SAC)
    python -m benchmarks.pomdp_learning --seeds 0 1 2      # add seeds 1 and 2
    python -m benchmarks.pomdp_learning --runs epr_L4 --seeds 1

It prints a table (mean and std over seeds of the last evaluation, and of the best one) and writes
``benchmarks/results/pomdp_learning.json`` (:class:`benchmarks.protocol.RunResult` records) and
``benchmarks/results/pomdp_learning.png`` (IQM over seeds, 95% CI; unfinished runs are not drawn).
"""

import argparse
import json
import pathlib
import shutil
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env

import sb3_epr  # noqa: F401  (registers the NoVel-v5 envs)
from benchmarks.protocol import (
    EvalProtocol,
    RunResult,
    group_runs,
    load_header,
    load_results,
    plot_curves,
    print_table,
    save_results,
    seed_statistics,
)
from sb3_epr import EPR

RESULTS = pathlib.Path(__file__).parent / "results"
CHECKPOINTS = pathlib.Path.home() / ".cache" / "sb3_epr" / "pomdp_learning"
LEARNING_STARTS = 5_000


def sac(env: Any, seed: int) -> BaseAlgorithm:
    """SB3's SAC with its defaults (actor and critics 256x256), the same warm-up as EPR."""
    return SAC("MlpPolicy", env, seed=seed, learning_starts=LEARNING_STARTS)


def epr(history_length: int) -> Callable[[Any, int], BaseAlgorithm]:
    """
    EPR with its defaults (CPU-sized: f and g 256x256, d = 64, n = 256) and a window of ``history_length`` steps.

    :param history_length: L
    """

    def make(env: Any, seed: int) -> BaseAlgorithm:
        return EPR("MlpPolicy", env, seed=seed, learning_starts=LEARNING_STARTS, history_length=history_length)

    return make


ENV_ID = "HopperNoVel-v5"
# name -> algorithm factory
RUNS: dict[str, Callable[[Any, int], BaseAlgorithm]] = {
    "epr_L4": epr(4),
    "sac": sac,
    "epr_L1": epr(1),
}
DEFAULT_RUNS = ["epr_L4", "sac"]


class Checkpoint(BaseCallback):
    """
    Called by the EvalCallback after each evaluation: save the model, its replay buffer and the curve so far.

    :param directory: where to write ``model.zip``, ``buffer.pkl`` and ``state.json``
    :param config: the run's configuration (a checkpoint is only resumed with the same one)
    :param wall_offset: wall seconds spent before this process (by the runs this one resumes)
    """

    def __init__(self, directory: pathlib.Path, config: dict[str, Any], wall_offset: float):
        super().__init__()
        self.directory = directory
        self.config = config
        self.wall_offset = wall_offset
        self.start = time.perf_counter()

    def _on_step(self) -> bool:
        assert isinstance(self.parent, EvalCallback)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.model.save(self.directory / "model.zip")
        self.model.save_replay_buffer(self.directory / "buffer.pkl")  # type: ignore[attr-defined]
        state = {
            "config": self.config,
            "num_timesteps": self.model.num_timesteps,
            "timesteps": [int(t) for t in self.parent.evaluations_timesteps],
            "results": [[float(r) for r in rs] for rs in self.parent.evaluations_results],
            "wall_s": self.wall_offset + time.perf_counter() - self.start,
        }
        (self.directory / "state.json").write_text(json.dumps(state))
        return True


def run_one(
    name: str, seed: int, steps: int, eval_freq: int, eval_episodes: int, checkpoint_dir: pathlib.Path
) -> RunResult:
    """
    Train one run and evaluate it along the way (resuming its checkpoint if there is one).

    :param name: key of :data:`RUNS`
    :param seed: seed of the algorithm and of the training env (the eval env gets ``10_000 + seed``)
    :param steps: env steps
    :param eval_freq: evaluate every ``eval_freq`` steps
    :param eval_episodes: episodes per evaluation
    :param checkpoint_dir: the run's checkpoint folder
    :return: the run (evaluation curve, wall time, ``extra["resumed_at"]``)
    """
    config = {"steps": steps, "eval_freq": eval_freq, "eval_episodes": eval_episodes}
    env = make_vec_env(ENV_ID, n_envs=1, seed=seed)
    eval_env = make_vec_env(ENV_ID, n_envs=1, seed=10_000 + seed)
    model = RUNS[name](env, seed)
    state_file = checkpoint_dir / "state.json"
    state = json.loads(state_file.read_text()) if state_file.exists() else None
    if state is not None and state["config"] != config:
        state = None
    wall_offset = 0.0 if state is None else state["wall_s"]
    callback = EvalProtocol(eval_freq, eval_episodes).callback(
        eval_env, callback_after_eval=Checkpoint(checkpoint_dir, config, wall_offset)
    )
    remaining = steps
    if state is not None:
        print(f"  resuming from its checkpoint at {state['num_timesteps']} steps", flush=True)
        model = type(model).load(checkpoint_dir / "model.zip", env=env)
        model.load_replay_buffer(checkpoint_dir / "buffer.pkl")  # type: ignore[attr-defined]
        callback.evaluations_timesteps = list(state["timesteps"])
        callback.evaluations_results = [list(r) for r in state["results"]]
        remaining = steps - state["num_timesteps"]
    start = time.perf_counter()
    model.learn(remaining, callback=callback, reset_num_timesteps=state is None)
    wall = wall_offset + time.perf_counter() - start
    shutil.rmtree(checkpoint_dir, ignore_errors=True)
    return RunResult.from_callback(
        callback,
        algo=name,
        env=ENV_ID,
        seed=seed,
        wall_s=wall,
        extra={"resumed_at": None if state is None else state["num_timesteps"]},
    )


def partial_runs(checkpoints: pathlib.Path) -> dict[str, RunResult]:
    """
    The curves so far of the runs that have a checkpoint (unfinished), keyed ``name@seed``.

    :param checkpoints: the folder of the runs' checkpoint folders
    :return: each unfinished run, ``extra["num_timesteps"]`` the steps it reached
    """
    out = {}
    for state_file in sorted(checkpoints.glob("*/state.json")):
        state = json.loads(state_file.read_text())
        name, seed = state_file.parent.name.rsplit("@", 1)
        out[state_file.parent.name] = RunResult(
            algo=name,
            env=ENV_ID,
            seed=int(seed),
            timesteps=state["timesteps"],
            mean_returns=[float(np.mean(r)) for r in state["results"]],
            wall_s=state["wall_s"],
            config=state["config"],
            extra={"num_timesteps": state["num_timesteps"]},
        )
    return out


def summarize(results: dict[str, RunResult]) -> list[dict[str, Any]]:
    """
    :param results: finished runs, keyed ``name@seed``
    :return: one row per run name: seeds (the list), :func:`~benchmarks.protocol.seed_statistics` of its runs
    """
    groups = group_runs(results.values())
    return [
        {"run": name, **seed_statistics(groups[name]), "seeds": sorted(r.seed for r in groups[name])}
        for name in RUNS
        if name in groups
    ]


def plot(results: dict[str, RunResult], path: pathlib.Path) -> None:
    """
    The learning curves of the finished runs (IQM over seeds, 95% CI).

    :param results: finished runs
    :param path: PNG file
    """
    groups = group_runs(results.values())
    plot_curves({ENV_ID: {name: groups[name] for name in RUNS if name in groups}}, path)


def write(path: pathlib.Path, results: dict[str, RunResult], partial: dict[str, RunResult]) -> list[dict[str, Any]]:
    """
    Write the summary, the finished runs and the unfinished ones (``partial``, not in the summary).

    :param path: the JSON file
    :param results: finished runs
    :param partial: unfinished runs
    :return: the summary rows
    """
    rows = summarize(results)
    save_results(path, results, rows, env=ENV_ID, partial={key: run.to_json() for key, run in partial.items()})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", nargs="*", default=DEFAULT_RUNS, choices=list(RUNS))
    parser.add_argument("--seeds", nargs="*", type=int, default=[0])
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--eval-freq", type=int, default=5_000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS / "pomdp_learning.json")
    parser.add_argument("--checkpoint-dir", type=pathlib.Path, default=CHECKPOINTS)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    results, _ = load_results(args.out)
    # unfinished runs of earlier calls without a checkpoint here (e.g. from another machine) are kept as they are
    kept_partial = {key: RunResult.from_json(run) for key, run in load_header(args.out).get("partial", {}).items()}

    def partial() -> dict[str, RunResult]:
        merged = {**kept_partial, **partial_runs(args.checkpoint_dir)}
        return {key: value for key, value in merged.items() if key not in results}

    config = {"steps": args.steps, "eval_freq": args.eval_freq, "eval_episodes": args.eval_episodes}
    # seed-major order: one seed of every run first
    for seed in args.seeds:
        for name in args.runs:
            key = f"{name}@{seed}"
            if key in results and results[key].config == config:
                continue
            print(f"running {key} ...", flush=True)
            run = run_one(name, seed, args.steps, args.eval_freq, args.eval_episodes, args.checkpoint_dir / key)
            run.config = config
            results[key] = run
            write(args.out, results, partial())
            plot(results, args.out.with_suffix(".png"))
    rows = write(args.out, results, partial())
    print(f"\n{ENV_ID}, {args.steps} steps, last / best of deterministic evaluations ({args.eval_episodes} episodes each)")
    print_table(
        [{**row, "seeds": ",".join(str(s) for s in row["seeds"])} for row in rows],
        ["run", "seeds", "final_mean", "final_std", "score_mean", "best_mean", "wall_s_mean"],
    )
    for key, unfinished in partial().items():
        print(f"unfinished: {key} at {unfinished.extra['num_timesteps']} steps, evaluations {unfinished.mean_returns}")
    if results:
        plot(results, args.out.with_suffix(".png"))
        print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
