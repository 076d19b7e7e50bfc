"""
Learning benchmark on a MuJoCo POMDP: EPR with a history window against SB3 SAC on ``HopperNoVel-v5``
(Hopper-v5 with the velocities masked out, see :mod:`sb3_epr.wrappers.pomdp`).

Every run is evaluated deterministically every ``--eval-freq`` steps over ``--eval-episodes`` episodes with SB3's
EvalCallback (EPR's ``predict`` carries the history window as its state, so EvalCallback works unchanged).
Finished runs are stored in the JSON file and not recomputed, so a later call can add seeds
(delete the file, or change ``--steps``/``--eval-*``, to start over). A run in progress is checkpointed after each
evaluation (model, replay buffer and curve, in ``--checkpoint-dir``): a killed run resumes from its last evaluation
(with a fresh env episode), and its curve so far is listed under ``partial`` in the JSON file.

    python benchmarks/pomdp_learning.py --seeds 0          # one seed of every run (EPR L=4 and SAC)
    python benchmarks/pomdp_learning.py --seeds 0 1 2      # add seeds 1 and 2
    python benchmarks/pomdp_learning.py --runs epr_L4 --seeds 1

It prints a table (mean and std over seeds of the last evaluation, and of the best one) and writes
``benchmarks/results/pomdp_learning.json`` and ``benchmarks/results/pomdp_learning.png``.
"""

import argparse
import json
import pathlib
import shutil
import sys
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
from sb3_epr import EPR

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from learning import curve_of, deterministic_eval, final_statistics  # the shared evaluation protocol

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
) -> dict[str, Any]:
    """
    Train one run and evaluate it along the way (resuming its checkpoint if there is one).

    :param name: key of :data:`RUNS`
    :param seed: seed of the algorithm and of the training env (the eval env gets ``10_000 + seed``)
    :param steps: env steps
    :param eval_freq: evaluate every ``eval_freq`` steps
    :param eval_episodes: episodes per evaluation
    :param checkpoint_dir: the run's checkpoint folder
    :return: the evaluation curve and the wall time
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
    callback = deterministic_eval(
        eval_env, eval_freq, eval_episodes, callback_after_eval=Checkpoint(checkpoint_dir, config, wall_offset)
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
    return {
        "run": name,
        "env": ENV_ID,
        "seed": seed,
        **curve_of(callback),
        "wall_s": wall,
        "resumed_at": None if state is None else state["num_timesteps"],
    }


def partial_runs(checkpoints: pathlib.Path) -> dict[str, dict[str, Any]]:
    """The curves so far of the runs that have a checkpoint (unfinished), keyed ``name@seed``."""
    out = {}
    for state_file in sorted(checkpoints.glob("*/state.json")):
        state = json.loads(state_file.read_text())
        out[state_file.parent.name] = {
            "num_timesteps": state["num_timesteps"],
            "timesteps": state["timesteps"],
            "mean_returns": [float(np.mean(r)) for r in state["results"]],
            "wall_s": state["wall_s"],
            "config": state["config"],
        }
    return out


def summarize(results: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """
    :param results: finished runs, keyed ``name@seed``
    :return: one row per run name: seeds, mean/std of the last evaluation, mean of the best, mean wall time
    """
    rows = []
    for name in RUNS:
        done = [r for r in results.values() if r["run"] == name]
        if not done:
            continue
        rows.append({"run": name, "seeds": sorted(r["seed"] for r in done), **final_statistics(done)})
    return rows


def plot(results: dict[str, dict[str, Any]], path: pathlib.Path, partial: dict[str, dict[str, Any]] | None = None) -> None:
    """
    Mean curve over seeds (min-max band) of every run name; unfinished runs dashed.

    :param results: finished runs
    :param path: PNG file
    :param partial: unfinished runs, keyed ``name@seed``
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name in RUNS:
        runs = [r for r in results.values() if r["run"] == name]
        if not runs:
            continue
        length = min(len(r["mean_returns"]) for r in runs)
        curves = np.array([r["mean_returns"][:length] for r in runs])
        steps = runs[0]["timesteps"][:length]
        ax.plot(steps, curves.mean(0), label=f"{name} ({len(runs)} seed{'s' if len(runs) > 1 else ''})")
        ax.fill_between(steps, curves.min(0), curves.max(0), alpha=0.2)
    for key, run in (partial or {}).items():
        ax.plot(run["timesteps"], run["mean_returns"], linestyle="--", label=f"{key} (unfinished)")
    ax.set_title(ENV_ID)
    ax.set_xlabel("env steps")
    ax.set_ylabel("mean deterministic return")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def write(path: pathlib.Path, results: dict[str, dict[str, Any]], partial: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Write the summary, the finished runs and the unfinished ones (``partial``, not in the summary)."""
    rows = summarize(results)
    path.write_text(json.dumps({"env": ENV_ID, "summary": rows, "runs": results, "partial": partial}, indent=1))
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
    args.out.parent.mkdir(parents=True, exist_ok=True)
    previous = json.loads(args.out.read_text()) if args.out.exists() else {}
    results: dict[str, dict[str, Any]] = previous.get("runs", {})
    # unfinished runs of earlier calls without a checkpoint here (e.g. from another machine) are kept as they are
    kept_partial: dict[str, dict[str, Any]] = previous.get("partial", {})

    def partial() -> dict[str, dict[str, Any]]:
        merged = {**kept_partial, **partial_runs(args.checkpoint_dir)}
        return {key: value for key, value in merged.items() if key not in results}

    config = {"steps": args.steps, "eval_freq": args.eval_freq, "eval_episodes": args.eval_episodes}
    # seed-major order: one seed of every run first
    for seed in args.seeds:
        for name in args.runs:
            key = f"{name}@{seed}"
            if key in results and results[key].get("config") == config:
                continue
            print(f"running {key} ...", flush=True)
            run = run_one(name, seed, args.steps, args.eval_freq, args.eval_episodes, args.checkpoint_dir / key)
            results[key] = {**run, "config": config}
            write(args.out, results, partial())
            plot(results, args.out.with_suffix(".png"), partial())
    rows = write(args.out, results, partial())
    print(f"\n{ENV_ID}, {args.steps} steps, last / best of deterministic evaluations ({args.eval_episodes} episodes each)")
    print(f"{'run':10s} {'seeds':>9s} {'final mean':>11s} {'final std':>10s} {'best mean':>10s} {'wall s':>8s}")
    for row in rows:
        seeds = ",".join(str(s) for s in row["seeds"])
        print(
            f"{row['run']:10s} {seeds:>9s} {row['final_mean']:11.1f} {row['final_std']:10.1f} "
            f"{row['best_mean']:10.1f} {row['wall_s_mean']:8.0f}"
        )
    for key, run in partial().items():
        print(f"unfinished: {key} at {run['num_timesteps']} steps, evaluations {run['mean_returns']}")
    if results or partial():
        plot(results, args.out.with_suffix(".png"), partial())
        print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
