"""
Benchmark grid: algorithms x envs x seeds on Ray, every run an rl-zoo3 training run, summarised with rliable.

    python -m benchmarks.compare                                         # the default (small, CPU) grid
    python -m benchmarks.compare --envs HalfCheetahNoVel-v5 --steps 200000 --seeds 0 1 2 3 \\
        --eval-freq 5000 --eval-episodes 10 --epr-config zoo_configs/epr_paper.yml --gpus-per-run 0.25
    python -m benchmarks.compare --address auto                          # on a running Ray cluster
    python -m benchmarks.compare --config learning                       # a named configuration (CONFIGURATIONS)

Algorithms (``--algos``): EPR (``zoo_configs/epr.yml``); SB3 SAC; sb3-contrib TQC and CrossQ; SAC on rl-zoo3's
``HistoryWrapper`` (the paper's "MLP history" baseline) and sb3-contrib RecurrentPPO, both on POMDP ids only
(``*NoVel*``, ``*-pomdp-*``), as are SAC+GRU and SAC+Transformer (SAC on the same HistoryWrapper with a GRU or a
causal Transformer features extractor, ``sb3_epr.common.history_encoders``) and EPR+GRU (EPR with a GRU in its
history encoder f, ``zoo_configs/benchmark/epr_gru.yml``). The peers' hyper-parameters are in
``zoo_configs/benchmark/<algo>.yml`` (rl-zoo3's own entries where it has one). SAC (SB3) is SB3's SAC at its own
defaults (``zoo_configs/benchmark/sac_sb3.yml``); EPR (detached), EPR (compiled) and EPR (no bonus) are EPR with
``critic_trains_encoder=False``, ``compile_update=True`` or ``bonus_coef=0`` (on ``--epr-config``, as EPR).

``--config NAME`` takes the settings of a named configuration (:data:`CONFIGURATIONS`: algorithms, envs, seeds,
steps, evaluation protocol, ``--params``, results folder); options given with it override them.

Each run is ``python -m sb3_epr.zoo train --algo A --env E --seed S -n STEPS --eval-freq N --eval-episodes K``,
executed inside a Ray task (one CPU each, ``--gpus-per-run`` GPUs): the evaluation protocol is rl-zoo3's
EvalCallback, deterministic, every N steps over K episodes, identical for every algorithm. ``ray.init()`` starts a
local Ray instance (``--num-cpus`` parallel runs) unless ``--address`` names a cluster (or ``RAY_ADDRESS`` is set).

A finished run is stored as ``<out>/runs/<algo>__<env>__<seed>.json`` (a :class:`benchmarks.protocol.RunResult`
record, ``config`` the settings it must match) and is not recomputed (same steps and protocol); an interrupted run
starts over. The summary uses rliable: for each (env, algorithm) the IQM of the
seeds' scores with a 95% stratified bootstrap confidence interval; the aggregate IQM, median, mean and optimality
gap over envs of min-max normalised scores; and the probability of improvement of EPR over each peer on their
shared envs. A run's score is its mean deterministic return over its last ``--final-evals`` evaluations (the paper
averages the last 4). Each run's wall time (``wall_s``, evaluations included) is stored with it, and the table's
cost column gives each algorithm's env steps per second of wall time over its runs. It writes
``<out>/compare.json``, ``<out>/compare.md`` (the table), and PNGs: learning curves (IQM over seeds, 95% CI),
aggregate metrics and probability of improvement. ``--docs-page PATH`` copies the table into the page PATH between
``<!-- NAME:start -->`` and ``<!-- NAME:end -->`` (``--docs-block NAME``, default ``compare``).
"""

import argparse
import csv
import json
import os
import pathlib
import platform
import shlex
import shutil
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from benchmarks.protocol import (
    RunResult,
    env_steps_per_second,
    final_score,
    arguments,
    improvement_intervals,
    interval_estimates,
    interval_text,
    iqm,
    iqm_intervals,
    markdown_table,
    plot_curves,
    write_json,
    write_text,
)

ROOT = pathlib.Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
CONFIGS = ROOT / "zoo_configs"


def block_markers(block: str) -> tuple[str, str]:
    """The markers of a docs page's block ``block``: ``<!-- block:start -->`` and ``<!-- block:end -->``."""
    return f"<!-- {block}:start -->", f"<!-- {block}:end -->"


@dataclass(frozen=True)
class AlgoSpec:
    """
    One algorithm of the grid.

    :param zoo_algo: the rl-zoo3 ``--algo`` name
    :param config: the rl-zoo3 ``--conf-file``
    :param label: name in tables and plots
    :param pomdp_only: run it on POMDP env ids only
    :param params: rl-zoo3 ``-params`` overrides of this algorithm, before the grid's ``--params``
    """

    zoo_algo: str
    config: pathlib.Path
    label: str
    pomdp_only: bool = False
    params: tuple[str, ...] = ()


ALGOS: dict[str, AlgoSpec] = {
    "epr": AlgoSpec("epr", CONFIGS / "epr.yml", "EPR"),
    "sac": AlgoSpec("sac", CONFIGS / "benchmark" / "sac.yml", "SAC"),
    "tqc": AlgoSpec("tqc", CONFIGS / "benchmark" / "tqc.yml", "TQC"),
    "crossq": AlgoSpec("crossq", CONFIGS / "benchmark" / "crossq.yml", "CrossQ"),
    "sac_history": AlgoSpec("sac", CONFIGS / "benchmark" / "sac_history.yml", "SAC+history", pomdp_only=True),
    "recurrent_ppo": AlgoSpec("ppo_lstm", CONFIGS / "benchmark" / "ppo_lstm.yml", "RecurrentPPO", pomdp_only=True),
    "sac_gru": AlgoSpec("sac", CONFIGS / "benchmark" / "sac_gru.yml", "SAC+GRU", pomdp_only=True),
    "sac_transformer": AlgoSpec("sac", CONFIGS / "benchmark" / "sac_transformer.yml", "SAC+Transformer", pomdp_only=True),
    "epr_gru": AlgoSpec("epr", CONFIGS / "benchmark" / "epr_gru.yml", "EPR+GRU", pomdp_only=True),
    "epr_detached": AlgoSpec("epr", CONFIGS / "epr.yml", "EPR (detached)", params=("critic_trains_encoder:False",)),
    "epr_compiled": AlgoSpec("epr", CONFIGS / "epr.yml", "EPR (compiled)", params=("compile_update:True",)),
    "epr_no_bonus": AlgoSpec("epr", CONFIGS / "epr.yml", "EPR (no bonus)", params=("bonus_coef:0.0",)),
    "sac_sb3": AlgoSpec("sac", CONFIGS / "benchmark" / "sac_sb3.yml", "SAC (SB3)"),
    "sac_sb3_history": AlgoSpec(
        "sac",
        CONFIGS / "benchmark" / "sac_sb3.yml",
        "SAC (SB3)+history",
        pomdp_only=True,
        params=("env_wrapper:[{'rl_zoo3.wrappers.HistoryWrapper':{'horizon':4}}]",),
    ),
}

# Named configurations (--config NAME): the settings of a grid whose results are committed, so that its command
# stays short. "learning": EPR against SB3's SAC on Pendulum-v1 and its POMDP, EPR's ablations (f detached from
# the critic, the compiled update) beside it; "pomdp_learning": EPR (L = 4) against SB3's SAC on HopperNoVel-v5;
# "exploration": EPR with the elliptical bonus (beta = 5) against EPR without it, small networks, on
# MountainCarContinuous-v0 (the sparse DM Control tasks with --envs).
CONFIGURATIONS: dict[str, dict[str, Any]] = {
    "learning": dict(
        algos=["epr", "epr_detached", "epr_compiled", "sac_sb3", "sac_sb3_history"],
        envs=["Pendulum-v1", "PendulumNoVel-v1"],
        seeds=[0, 1, 2],
        steps=20_000,
        eval_freq=2_000,
        eval_episodes=5,
        out=RESULTS / "learning",
    ),
    "pomdp_learning": dict(
        algos=["epr", "sac_sb3"],
        envs=["HopperNoVel-v5"],
        seeds=[0, 1],
        steps=50_000,
        eval_freq=5_000,
        eval_episodes=5,
        params=["learning_starts:5000"],
        out=RESULTS / "pomdp_learning",
    ),
    "exploration": dict(
        algos=["epr", "epr_no_bonus"],
        envs=["MountainCarContinuous-v0"],
        seeds=[0, 1, 2],
        steps=50_000,
        eval_freq=5_000,
        eval_episodes=3,
        epr_config=str(CONFIGS / "benchmark" / "epr_exploration.yml"),
        out=RESULTS / "exploration",
    ),
}


def is_pomdp(env_id: str) -> bool:
    """Whether ``env_id`` is one of the partially observed ids (masked velocities)."""
    return "NoVel" in env_id or "-pomdp" in env_id


def run_key(algo: str, env_id: str, seed: int) -> str:
    """File-name key of one run."""
    return f"{algo}__{env_id}__{seed}"


def grid(algos: list[str], envs: list[str], seeds: list[int]) -> list[tuple[str, str, int]]:
    """The (algo, env, seed) runs of the grid (POMDP-only algorithms skip the fully observed envs)."""
    return [
        (algo, env_id, seed)
        for env_id in envs
        for algo in algos
        if is_pomdp(env_id) or not ALGOS[algo].pomdp_only
        for seed in seeds
    ]


def zoo_arguments(spec: dict[str, Any], log_folder: str) -> list[str]:
    """The ``python -m sb3_epr.zoo`` arguments of one run (the same for the grid and for a run by hand)."""
    algo = ALGOS[spec["algo"]]
    follows_epr_config = algo.zoo_algo == "epr" and algo.config == ALGOS["epr"].config  # EPR and its ablations
    config = spec["epr_config"] if follows_epr_config else str(algo.config)
    arguments = [
        "train",
        "--algo",
        algo.zoo_algo,
        "--env",
        spec["env"],
        "--seed",
        str(spec["seed"]),
        "-n",
        str(spec["steps"]),
        "--eval-freq",
        str(spec["eval_freq"]),
        "--eval-episodes",
        str(spec["eval_episodes"]),
        "--conf-file",
        config,
        "-f",
        log_folder,
        "--num-threads",
        str(spec["threads"]),
        "--device",
        spec["device"],
        "--verbose",
        "0",
    ]
    params = list(spec.get("params") or [])
    if spec.get("diagnostics") and algo.zoo_algo == "epr":  # DiagnosticsCallback -> <log_folder>/diagnostics.jsonl
        options = dict(env_id=spec["env"], eval_freq=spec["eval_freq"], n_eval_episodes=5, log_path=log_folder)
        params.append(f"callback:[{{'sb3_epr.epr.diagnostics.DiagnosticsCallback': {options!r}}}]")
    return arguments + (["-params", *params] if params else [])


def read_diagnostics(log_folder: str) -> list[dict[str, float]]:
    """The records of a run's DiagnosticsCallback (``--diagnostics``), one per evaluation; [] without it."""
    path = pathlib.Path(log_folder) / "diagnostics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def run_folder(log_folder: str, spec: dict[str, Any]) -> pathlib.Path:
    """The folder where rl-zoo3 wrote one run's files (run id 1 of the run's own log folder)."""
    return pathlib.Path(log_folder) / ALGOS[spec["algo"]].zoo_algo / f"{spec['env']}_1"


def read_evaluations(log_folder: str, spec: dict[str, Any]) -> dict[str, Any]:
    """The learning curve that rl-zoo3's EvalCallback wrote (``evaluations.npz``) for one run."""
    path = run_folder(log_folder, spec) / "evaluations.npz"
    data = np.load(path)
    returns = data["results"].mean(axis=1)
    return {"timesteps": [int(t) for t in data["timesteps"]], "mean_returns": [float(r) for r in returns]}


def evaluation_wall_times(log_folder: str, spec: dict[str, Any], timesteps: list[int], started_at: float,
                          wall: float) -> list[float] | None:
    """
    Seconds from the run's start until each evaluation's result was in, from the training env's Monitor file
    (``0.monitor.csv``: each episode's length and end time): the end of the training episode during which the
    evaluation at step T ran (the first episode whose cumulative length reaches T), so it includes the evaluation;
    the run's wall time for an evaluation after the last finished episode. None without a Monitor file.

    :param log_folder: the run's rl-zoo3 log folder
    :param spec: the run's spec (``algo``, ``env``)
    :param timesteps: the evaluations' env steps
    :param started_at: ``time.time()`` when the run started (the Monitor's times count from its own creation)
    :param wall: the run's wall time
    """
    path = run_folder(log_folder, spec) / "0.monitor.csv"
    if not path.exists():
        return None
    with path.open() as file:
        header = json.loads(file.readline().removeprefix("#"))
        rows = list(csv.DictReader(file))
    offset = float(header["t_start"]) - started_at
    ends = np.cumsum([int(row["l"]) for row in rows])
    times = [offset + float(row["t"]) for row in rows]
    indices = np.searchsorted(ends, timesteps, side="left")
    return [times[i] if i < len(times) else wall for i in indices]


def run_one(spec: dict[str, Any]) -> dict[str, Any]:
    """
    Train one run through the rl-zoo3 launcher and return its learning curve (this is the Ray task).

    :param spec: algo, env, seed, steps, eval_freq, eval_episodes, threads, device, epr_config, log_root
    :return: the spec plus ``timesteps``, ``mean_returns``, ``wall_s`` and the host name
    """
    import torch as th

    from sb3_epr import zoo

    th.set_num_threads(spec["threads"])
    log_folder = str(pathlib.Path(spec["log_root"]) / run_key(spec["algo"], spec["env"], spec["seed"]))
    shutil.rmtree(log_folder, ignore_errors=True)  # an interrupted run starts over (run id 1)
    started_at, start = time.time(), time.perf_counter()
    zoo.main(zoo_arguments(spec, log_folder))
    wall = time.perf_counter() - start
    record = {**spec, **read_evaluations(log_folder, spec), "wall_s": wall, "host": platform.node()}
    record["eval_wall_s"] = evaluation_wall_times(log_folder, spec, record["timesteps"], started_at, wall)
    if spec.get("diagnostics"):
        record["diagnostics"] = read_diagnostics(log_folder)
    return record


def portable_path(path: str | None) -> str | None:
    """
    A config path as the checkout names it: ``zoo_configs/...`` for a file in a checkout's ``zoo_configs`` folder
    (this one or another: a stored run with ``/old/checkout/zoo_configs/epr.yml`` matches ``zoo_configs/epr.yml``),
    the path itself otherwise. Stored runs then stay valid in any checkout.
    """
    if path is None:
        return None
    parts = pathlib.Path(path).parts
    if "zoo_configs" in parts:
        return str(pathlib.Path(*parts[len(parts) - 1 - parts[::-1].index("zoo_configs") :]))
    return str(path)


def protocol(spec: dict[str, Any]) -> dict[str, Any]:
    """What a stored run must match to be reused (the EPR config path relative to the checkout)."""
    keys = ("algo", "env", "seed", "steps", "eval_freq", "eval_episodes", "epr_config", "params")
    values = {key: spec.get(key) for key in keys}
    values["epr_config"] = portable_path(values["epr_config"])
    return values


def run_result(record: dict[str, Any]) -> RunResult:
    """
    The :class:`~benchmarks.protocol.RunResult` of what :func:`run_one` returns: ``config`` is the run's
    :func:`protocol`, the rest of the spec and the host go to ``extra``.

    :param record: the spec plus ``timesteps``, ``mean_returns``, ``wall_s`` and ``host``
    """
    curve = ("algo", "env", "seed", "timesteps", "mean_returns", "wall_s")
    extra = {key: value for key, value in record.items() if key not in curve and key not in protocol(record)}
    return RunResult(
        algo=record["algo"],
        env=record["env"],
        seed=record["seed"],
        timesteps=record["timesteps"],
        mean_returns=record["mean_returns"],
        wall_s=record["wall_s"],
        config=protocol(record),
        extra=extra,
    )


def load_run(path: pathlib.Path) -> RunResult:
    """
    A stored run file (a :class:`~benchmarks.protocol.RunResult` record).

    :param path: ``<out>/runs/<key>.json``
    """
    return RunResult.from_json(json.loads(path.read_text()))


def run_grid(
    specs: list[dict[str, Any]],
    out: pathlib.Path,
    args: argparse.Namespace,
    run_missing: bool = True,
) -> dict[str, RunResult]:
    """
    Run the missing runs of ``specs`` on Ray and return every run's result (stored and new).

    :param specs: the runs of the grid
    :param out: the results folder (``out/runs/*.json``)
    :param args: the command-line arguments (Ray address, CPUs, GPUs per run)
    :param run_missing: False: run nothing, return the stored runs only (``--stored-only``)
    :return: run key -> result
    """
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    results: dict[str, RunResult] = {}
    todo = []
    for spec in specs:
        key = run_key(spec["algo"], spec["env"], spec["seed"])
        path = runs_dir / f"{key}.json"
        if path.exists():
            stored = load_run(path)
            if protocol(stored.config) == protocol(spec):
                results[key] = stored
                continue
        todo.append(spec)
    print(f"{len(specs)} runs in the grid, {len(results)} already done, {len(todo)} to run", flush=True)
    if not run_missing and todo:
        print(f"--stored-only: not running the {len(todo)} missing runs", flush=True)
        return results
    if not todo:
        return results

    import ray

    # Ray starts its workers at nice 15 by default: on a shared machine they would get little CPU next to other
    # jobs, unlike the same runs started by hand. Keep them at the driver's priority (set RAY_worker_niceness to
    # change it; it applies to a local instance).
    os.environ.setdefault("RAY_worker_niceness", "0")
    address = args.address or os.environ.get("RAY_ADDRESS")
    init_kwargs: dict[str, Any] = dict(include_dashboard=False, log_to_driver=args.verbose)
    if address:
        init_kwargs["address"] = address
        if args.ship_code:
            init_kwargs["runtime_env"] = {
                "working_dir": str(ROOT),
                "excludes": [".venv", ".git", "benchmarks/results", "logs"],
            }
    else:
        init_kwargs.update(num_cpus=args.num_cpus, num_gpus=args.num_gpus)
    ray.init(**init_kwargs)
    try:
        task = ray.remote(run_one).options(num_cpus=1, num_gpus=args.gpus_per_run, max_retries=0)
        pending = {task.remote(spec): spec for spec in todo}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            spec = pending.pop(done[0])
            key = run_key(spec["algo"], spec["env"], spec["seed"])
            try:
                result = run_result(ray.get(done[0]))
            except Exception as error:  # a failed run is reported, the others go on
                print(f"FAILED {key}: {error}", flush=True)
                continue
            write_json(runs_dir / f"{key}.json", result.to_json())
            results[key] = result
            print(f"done {key}: final {result.mean_returns[-1]:.1f} in {result.wall_s:.0f} s", flush=True)
    finally:
        ray.shutdown()
    return results


def summarize(
    results: dict[str, RunResult], algos: list[str], envs: list[str], seeds: list[int], final_evals: int, reps: int
) -> dict[str, Any]:
    """
    rliable summary: per-env IQM with 95% stratified bootstrap CIs, aggregate metrics on min-max normalised
    scores, and the probability of improvement of EPR over each peer.

    :return: a JSON-able dict (``per_env``, ``aggregate``, ``probability_of_improvement``, ``scores``)
    """
    # scores[algo][env]: one score per seed (only complete (algo, env) cells, same seeds)
    scores: dict[str, dict[str, np.ndarray]] = {}
    for algo in algos:
        for env_id in envs:
            cell = [results.get(run_key(algo, env_id, seed)) for seed in seeds]
            if all(r is not None for r in cell):
                scores.setdefault(algo, {})[env_id] = np.array([final_score(r.mean_returns, final_evals) for r in cell])  # type: ignore[union-attr]

    per_env: dict[str, dict[str, Any]] = {}
    for env_id in envs:
        cells = {ALGOS[a].label: s[env_id] for a, s in scores.items() if env_id in s}
        if not cells:
            continue
        per_env[env_id] = {
            label: {**interval, "n": len(cells[label])} for label, interval in iqm_intervals(cells, reps).items()
        }

    # Aggregate over envs on scores normalised to [0, 1] by the min and max score of all runs on that env
    bounds = {}
    for env_id in envs:
        values = np.concatenate([s[env_id] for s in scores.values() if env_id in s] or [np.zeros(1)])
        bounds[env_id] = (float(values.min()), float(values.max()))
    aggregate_matrices = {}
    for algo, cells in scores.items():
        columns = [
            (cells[e] - bounds[e][0]) / max(bounds[e][1] - bounds[e][0], 1e-8) for e in envs if e in cells
        ]  # (n_seeds,) each
        aggregate_matrices[ALGOS[algo].label] = np.stack(columns, axis=1)

    def aggregate(x: np.ndarray) -> np.ndarray:
        # rliable's aggregate_median, aggregate_iqm, aggregate_mean, aggregate_optimality_gap (gamma = 1)
        task_means = np.mean(x, axis=0)
        return np.array([np.median(task_means), iqm(x), np.mean(task_means), 1.0 - np.mean(np.minimum(x, 1.0))])

    aggregate_summary: dict[str, Any] = {}
    if aggregate_matrices:
        point, interval = interval_estimates(aggregate_matrices, aggregate, reps)
        for label, matrix in aggregate_matrices.items():
            aggregate_summary[label] = {
                name: {"value": float(point[label][i]), "ci": [float(v) for v in interval[label][:, i]]}
                for i, name in enumerate(["median", "iqm", "mean", "optimality_gap"])
            }
            aggregate_summary[label]["n_envs"] = int(matrix.shape[1])

    labelled = {
        ALGOS[algo].label: {e: dict(zip(seeds, cell.tolist(), strict=True)) for e, cell in cells.items()}
        for algo, cells in scores.items()
    }
    poi = {} if "epr" not in scores else improvement_intervals(labelled, ALGOS["epr"].label, envs, reps)
    poi = {f"{ALGOS['epr'].label},{label}": value for label, value in poi.items()}

    # Cost: env steps per second of wall time (evaluations included) over all of an algorithm's runs
    steps_per_second = {}
    for algo in algos:
        speed = env_steps_per_second(r for r in results.values() if r.algo == algo)
        if speed is not None:
            steps_per_second[ALGOS[algo].label] = speed

    return {
        "steps_per_second": steps_per_second,
        "per_env": per_env,
        "aggregate": aggregate_summary,
        "probability_of_improvement": poi,
        "normalisation_bounds": bounds,
        "scores": {ALGOS[a].label: {e: s.tolist() for e, s in cells.items()} for a, cells in scores.items()},
    }


def markdown(summary: dict[str, Any], envs: list[str], labels: list[str], header: str) -> str:
    """The results table in Markdown."""
    rows = []
    for label in labels:
        agg = summary["aggregate"].get(label)
        n_envs = "" if agg is None else f" ({agg['n_envs']} env{'s' if agg['n_envs'] > 1 else ''})"
        speed = summary.get("steps_per_second", {}).get(label)
        rows.append([
            label,
            *(interval_text(summary["per_env"].get(env_id, {}).get(label)) for env_id in envs),
            interval_text(None if agg is None else agg["iqm"], 2) + n_envs,
            interval_text(summary["probability_of_improvement"].get(f"EPR,{label}"), 2),
            "—" if speed is None else f"{speed:.1f}",
        ])  # fmt: skip
    columns = ["algorithm", *envs, "aggregate IQM (normalised)", "P(EPR > algo)", "env steps/s"]
    return markdown_table(header, columns, rows)


def plot(
    results: dict[str, RunResult],
    summary: dict[str, Any],
    algos: list[str],
    envs: list[str],
    seeds: list[int],
    out: pathlib.Path,
    reps: int,
) -> list[pathlib.Path]:
    """Learning curves (IQM over seeds, 95% CI), aggregate metrics and probability of improvement, as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    panels: dict[str, dict[str, list[RunResult]]] = {}
    for env_id in envs:
        panels[env_id] = {}
        for algo in algos:
            cell = [results.get(run_key(algo, env_id, seed)) for seed in seeds]
            if all(cell):
                panels[env_id][ALGOS[algo].label] = cell  # type: ignore[assignment]
    paths = [plot_curves(panels, out / "learning_curves.png", reps=reps)]

    if summary["aggregate"]:
        names = ["median", "iqm", "mean", "optimality_gap"]
        labels = list(summary["aggregate"])
        point = {label: np.array([summary["aggregate"][label][n]["value"] for n in names]) for label in labels}
        interval = {label: np.array([summary["aggregate"][label][n]["ci"] for n in names]).T for label in labels}
        fig, _ = plot_utils.plot_interval_estimates(
            point,
            interval,
            metric_names=["Median", "IQM", "Mean", "Optimality Gap"],
            algorithms=labels,
            xlabel="min-max normalised score",
            subfigure_width=3.4,
            row_height=0.5,
        )
        paths.append(out / "aggregate.png")
        fig.savefig(paths[-1], dpi=100, bbox_inches="tight")
        plt.close(fig)
    if summary["probability_of_improvement"]:
        poi = summary["probability_of_improvement"]
        ax = plot_utils.plot_probability_of_improvement(
            {pair: value["value"] for pair, value in poi.items()},
            {pair: np.array(value["ci"]) for pair, value in poi.items()},
            figsize=(4, 0.6 + 0.5 * len(poi)),
        )
        paths.append(out / "probability_of_improvement.png")
        ax.figure.savefig(paths[-1], dpi=100, bbox_inches="tight")
        plt.close(ax.figure)
    return paths


def update_readme(readme: pathlib.Path, table: str, block: str = "compare") -> None:
    """
    Replace the text between the markers of ``readme``'s block ``block`` by ``table``.

    :param readme: the page
    :param table: the new text of the block
    :param block: the block's name (:func:`block_markers`); a page can hold several
    """
    opening, closing = block_markers(block)
    text = readme.read_text()
    start, end = text.find(opening), text.find(closing)
    if start < 0 or end < start:
        raise ValueError(f"{readme} has no {opening} ... {closing} block")
    write_text(readme, text[: start + len(opening)] + "\n" + table + text[end:])


def publish(out: pathlib.Path, name: str, table: str, report: dict[str, Any], docs_page: pathlib.Path | None,
            docs_block: str, figures: tuple[pathlib.Path, ...] = ()) -> None:
    """
    Write a report script's results: ``out/<name>.md`` (the table), ``out/<name>.json`` (the report), the table
    into the block ``docs_block`` of ``docs_page`` when one is given; then print the table and what was written.

    :param out: the results folder
    :param name: the files' stem (the script's name)
    :param table: the Markdown table
    :param report: the numbers
    :param docs_page: the page whose block takes the table (None: no page)
    :param docs_block: that block's name
    :param figures: figures the script wrote, named in the printed list
    """
    write_text(out / f"{name}.md", table)
    write_json(out / f"{name}.json", report)
    if docs_page is not None:
        update_readme(docs_page, table, docs_block)
    print(table)
    print("wrote " + ", ".join(str(path) for path in (out / f"{name}.json", out / f"{name}.md", *figures)))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = arguments(
        __doc__,
        seeds=[0, 1],
        steps=5000,
        eval_freq=500,
        eval_episodes=5,
        final_evals=4,
        threads=1,
        device="auto",
        reps=2000,
        out=RESULTS / "compare",
        docs_page=None,
        docs_block="compare",
    )
    parser.add_argument("--config", choices=list(CONFIGURATIONS), help="take the settings of a named configuration")
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    parser.add_argument("--envs", nargs="+", default=["Pendulum-v1", "PendulumNoVel-v1"])
    parser.add_argument("--epr-config", default=str(CONFIGS / "epr.yml"), help="EPR's rl-zoo3 config")
    parser.add_argument("--params", nargs="*", default=[], help="rl-zoo3 -params overrides for every run")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: start a local instance)")
    parser.add_argument("--num-cpus", type=int, default=None, help="local Ray: parallel runs (default: all cores)")
    parser.add_argument("--num-gpus", type=int, default=None, help="local Ray: GPUs to use (default: detected)")
    parser.add_argument("--gpus-per-run", type=float, default=0.0, help="GPU share of each run (e.g. 0.25)")
    parser.add_argument("--ship-code", action="store_true", help="cluster: upload this checkout as Ray working_dir")
    parser.add_argument("--diagnostics", action="store_true",
                        help="EPR runs: Q bias and batch diagnostics at every evaluation (benchmarks.diagnose plots them)")
    parser.add_argument("--verbose", action="store_true", help="show the runs' output")
    parser.add_argument("--stored-only", action="store_true",
                        help="run nothing: summarise the stored runs (a grid run in several parts, so far)")
    config = parser.parse_known_args(argv)[0].config
    if config is not None:
        parser.set_defaults(**CONFIGURATIONS[config])
    return parser.parse_args(argv)


def source_commit() -> str:
    """The commit of the checkout that runs the grid (``+dirty`` when it has uncommitted changes), for each run file."""
    import subprocess

    def git(*arguments: str) -> str:
        return subprocess.run(["git", *arguments], cwd=ROOT, capture_output=True, text=True, check=False).stdout.strip()

    commit = git("rev-parse", "HEAD") or "unknown"
    return commit + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    start = time.perf_counter()
    out: pathlib.Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    log_root = out / "logs"
    base = dict(
        steps=args.steps,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        epr_config=str(pathlib.Path(args.epr_config).resolve()),
        params=list(args.params),
        threads=args.threads,
        device=args.device,
        log_root=str(log_root.resolve()),
        commit=source_commit(),
        diagnostics=args.diagnostics,
    )
    specs = [
        {**base, "algo": a, "env": e, "seed": s, "params": [*ALGOS[a].params, *args.params]}
        for a, e, s in grid(args.algos, args.envs, args.seeds)
    ]
    results = run_grid(specs, out, args, run_missing=not args.stored_only)
    grid_wall = time.perf_counter() - start
    results = {k: v for k, v in results.items() if k in {run_key(s["algo"], s["env"], s["seed"]) for s in specs}}

    summary = summarize(results, args.algos, args.envs, args.seeds, args.final_evals, args.reps)
    labels = [ALGOS[a].label for a in args.algos]
    command = shlex.join(argv if argv is not None else sys.argv[1:])  # quoted: it pastes back into a shell
    header = (
        f"IQM over {len(args.seeds)} seeds [95% stratified bootstrap CI] of the mean deterministic return of the last "
        f"{args.final_evals} evaluations ({args.eval_episodes} episodes every {args.eval_freq} steps), after "
        f"{args.steps} env steps. Command: `python -m benchmarks.compare {command}`."
    )
    if len(results) < len(specs):
        header += (
            f" **Unfinished grid: {len(results)} of its {len(specs)} runs are stored**; a cell shows — until all"
            f" {len(args.seeds)} seeds of it are."
        )
    table = markdown(summary, args.envs, labels, header)
    write_text(out / "compare.md", table)
    paths = plot(results, summary, args.algos, args.envs, args.seeds, out, args.reps)
    total_wall = time.perf_counter() - start
    report = {
        "config": {k: v for k, v in vars(args).items() if k not in ("out", "docs_page", "docs_block", "stored_only")},
        "summary": summary,
        "runs": {key: run.to_json() for key, run in results.items()},
        "wall_s": {
            "grid": grid_wall,
            "total": total_wall,
            "runs_sum": float(sum(r.wall_s for r in results.values())),
        },
    }
    write_json(out / "compare.json", report)
    if args.docs_page is not None:
        update_readme(args.docs_page, table, args.docs_block)
    print()
    print(table)
    print(f"wrote {out / 'compare.json'}, {out / 'compare.md'}, " + ", ".join(str(p) for p in paths))
    print(f"wall time: grid {grid_wall:.1f} s, total {total_wall:.1f} s")
    return report


if __name__ == "__main__":
    main()
