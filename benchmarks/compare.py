"""
Benchmark grid: algorithms x envs x seeds on Ray, every run an rl-zoo3 training run, summarised with rliable.

    python -m benchmarks.compare                                         # the default (small, CPU) grid
    python -m benchmarks.compare --envs HalfCheetahNoVel-v5 --steps 200000 --seeds 0 1 2 3 \\
        --eval-freq 5000 --eval-episodes 10 --epr-config zoo_configs/epr_paper.yml --gpus-per-run 0.25
    python -m benchmarks.compare --address auto                          # on a running Ray cluster

Algorithms (``--algos``): EPR (``zoo_configs/epr.yml``); SB3 SAC; sb3-contrib TQC and CrossQ; SAC on rl-zoo3's
``HistoryWrapper`` (the paper's "MLP history" baseline) and sb3-contrib RecurrentPPO, both on POMDP ids only
(``*NoVel*``, ``*-pomdp-*``), as are SAC+GRU and SAC+Transformer (SAC on the same HistoryWrapper with a GRU or a
causal Transformer features extractor, ``sb3_epr.common.history_encoders``) and EPR+GRU (EPR with a GRU in its
history encoder f, ``zoo_configs/benchmark/epr_gru.yml``). The peers' hyper-parameters are in
``zoo_configs/benchmark/<algo>.yml`` (rl-zoo3's own entries where it has one).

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
aggregate metrics and probability of improvement. ``--docs-page`` copies the table into the docs' benchmarks page
(or ``--docs-page PATH`` into PATH; ``--readme PATH`` is an alias) between ``<!-- compare:start -->`` and
``<!-- compare:end -->``.
"""

import argparse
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
    improvement_probability,
    interval_estimates,
    iqm,
    iqm_intervals,
    is_run_record,
    plot_curves,
)

ROOT = pathlib.Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "compare"
CONFIGS = ROOT / "zoo_configs"


def block_markers(block: str) -> tuple[str, str]:
    """The markers of a docs page's block ``block``: ``<!-- block:start -->`` and ``<!-- block:end -->``."""
    return f"<!-- {block}:start -->", f"<!-- {block}:end -->"


README_START, README_END = block_markers("compare")  # the default block's markers
DOCS_PAGE = ROOT / "docs" / "guide" / "benchmarks.md"


@dataclass(frozen=True)
class AlgoSpec:
    """
    One algorithm of the grid.

    :param zoo_algo: the rl-zoo3 ``--algo`` name
    :param config: the rl-zoo3 ``--conf-file``
    :param label: name in tables and plots
    :param pomdp_only: run it on POMDP env ids only
    """

    zoo_algo: str
    config: pathlib.Path
    label: str
    pomdp_only: bool = False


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
    config = spec["epr_config"] if spec["algo"] == "epr" else str(algo.config)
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


def read_evaluations(log_folder: str, spec: dict[str, Any]) -> dict[str, Any]:
    """The learning curve that rl-zoo3's EvalCallback wrote (``evaluations.npz``) for one run."""
    algo = ALGOS[spec["algo"]].zoo_algo
    path = pathlib.Path(log_folder) / algo / f"{spec['env']}_1" / "evaluations.npz"
    data = np.load(path)
    returns = data["results"].mean(axis=1)
    return {"timesteps": [int(t) for t in data["timesteps"]], "mean_returns": [float(r) for r in returns]}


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
    start = time.perf_counter()
    zoo.main(zoo_arguments(spec, log_folder))
    wall = time.perf_counter() - start
    record = {**spec, **read_evaluations(log_folder, spec), "wall_s": wall, "host": platform.node()}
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
    The :class:`~benchmarks.protocol.RunResult` of what :func:`run_one` returns (also the schema of the run files
    written before RunResult): ``config`` is the run's :func:`protocol`, the rest of the spec and the host go to
    ``extra``.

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
    A stored run file (a RunResult record, or a record in the schema before it).

    :param path: ``<out>/runs/<key>.json``
    """
    record = json.loads(path.read_text())
    return RunResult.from_json(record) if is_run_record(record) else run_result(record)


def run_grid(
    specs: list[dict[str, Any]],
    out: pathlib.Path,
    args: argparse.Namespace,
    timings: dict[str, float] | None = None,
    run_missing: bool = True,
) -> dict[str, RunResult]:
    """
    Run the missing runs of ``specs`` on Ray and return every run's result (stored and new).

    :param specs: the runs of the grid
    :param out: the results folder (``out/runs/*.json``)
    :param args: the command-line arguments (Ray address, CPUs, GPUs per run)
    :param timings: if given, receives ``ray_init_s``, ``runs_s`` (first submission to last result) and
        ``ray_shutdown_s``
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
    timings = {} if timings is None else timings
    start = time.perf_counter()
    ray.init(**init_kwargs)
    timings["ray_init_s"] = time.perf_counter() - start
    try:
        start = time.perf_counter()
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
            (runs_dir / f"{key}.json").write_text(json.dumps(result.to_json(), indent=1))
            results[key] = result
            print(f"done {key}: final {result.mean_returns[-1]:.1f} in {result.wall_s:.0f} s", flush=True)
        timings["runs_s"] = time.perf_counter() - start
    finally:
        start = time.perf_counter()
        ray.shutdown()
        timings["ray_shutdown_s"] = time.perf_counter() - start
    return results


def probability_of_improvement(scores: dict[str, dict[str, np.ndarray]], envs: list[str], reps: int) -> dict[str, Any]:
    """P(EPR > peer) with 95% stratified bootstrap CIs, for each peer, on the envs they share (raw scores)."""
    if "epr" not in scores:
        return {}
    pairs = {}
    for algo, cells in scores.items():
        shared = [e for e in envs if e in cells and e in scores["epr"]]
        if algo == "epr" or not shared:
            continue
        pair = f"{ALGOS['epr'].label},{ALGOS[algo].label}"
        pairs[pair] = (np.stack([scores["epr"][e] for e in shared], 1), np.stack([cells[e] for e in shared], 1))
    if not pairs:
        return {}
    point, interval = interval_estimates(pairs, improvement_probability, reps)
    return {pair: {"value": float(point[pair]), "ci": [float(v) for v in interval[pair][:, 0]]} for pair in pairs}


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

    poi = probability_of_improvement(scores, envs, reps)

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
    lines = [header, "", "| algorithm | " + " | ".join(envs) + " | aggregate IQM (normalised) | P(EPR > algo) | env steps/s |"]
    lines.append("|---" * (len(envs) + 4) + "|")
    for label in labels:
        cells = []
        for env_id in envs:
            cell = summary["per_env"].get(env_id, {}).get(label)
            cells.append("—" if cell is None else f"{cell['iqm']:.1f} [{cell['ci'][0]:.1f}, {cell['ci'][1]:.1f}]")
        agg = summary["aggregate"].get(label)
        agg_text = "—" if agg is None else f"{agg['iqm']['value']:.2f} [{agg['iqm']['ci'][0]:.2f}, {agg['iqm']['ci'][1]:.2f}]"
        agg_text += "" if agg is None else f" ({agg['n_envs']} env{'s' if agg['n_envs'] > 1 else ''})"
        poi = summary["probability_of_improvement"].get(f"EPR,{label}")
        poi_text = "—" if poi is None else f"{poi['value']:.2f} [{poi['ci'][0]:.2f}, {poi['ci'][1]:.2f}]"
        speed = summary.get("steps_per_second", {}).get(label)
        speed_text = "—" if speed is None else f"{speed:.1f}"
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {agg_text} | {poi_text} | {speed_text} |")
    return "\n".join(lines) + "\n"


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
    readme.write_text(text[: start + len(opening)] + "\n" + table + text[end:])


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    parser.add_argument("--envs", nargs="+", default=["Pendulum-v1", "PendulumNoVel-v1"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--steps", type=int, default=5000, help="env steps per run (rl-zoo3's -n)")
    parser.add_argument("--eval-freq", type=int, default=500, help="evaluate every N env steps")
    parser.add_argument("--eval-episodes", type=int, default=5, help="K deterministic episodes per evaluation")
    parser.add_argument("--final-evals", type=int, default=4, help="a run's score averages its last evaluations")
    parser.add_argument("--epr-config", default=str(CONFIGS / "epr.yml"), help="EPR's rl-zoo3 config")
    parser.add_argument("--params", nargs="*", default=[], help="rl-zoo3 -params overrides for every run")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--device", default="auto", help="torch device of each run (auto: cuda if available)")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: start a local instance)")
    parser.add_argument("--num-cpus", type=int, default=None, help="local Ray: parallel runs (default: all cores)")
    parser.add_argument("--num-gpus", type=int, default=None, help="local Ray: GPUs to use (default: detected)")
    parser.add_argument("--gpus-per-run", type=float, default=0.0, help="GPU share of each run (e.g. 0.25)")
    parser.add_argument("--ship-code", action="store_true", help="cluster: upload this checkout as Ray working_dir")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap replications")
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS, help="results folder")
    parser.add_argument("--docs-page", "--readme", dest="docs_page", type=pathlib.Path, nargs="?", const=DOCS_PAGE,
                        default=None, help=f"copy the table into this page between the block's markers ({DOCS_PAGE})")
    parser.add_argument("--docs-block", default="compare", help="the block of --docs-page: <!-- NAME:start --> ... end")
    parser.add_argument("--diagnostics", action="store_true",
                        help="EPR runs: Q bias and batch diagnostics at every evaluation (benchmarks.diagnose plots them)")
    parser.add_argument("--verbose", action="store_true", help="show the runs' output")
    parser.add_argument("--stored-only", action="store_true",
                        help="run nothing: summarise the stored runs (a grid that spans sessions, so far)")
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
    specs = [dict(algo=a, env=e, seed=s, **base) for a, e, s in grid(args.algos, args.envs, args.seeds)]
    timings: dict[str, float] = {}
    results = run_grid(specs, out, args, timings, run_missing=not args.stored_only)
    grid_wall = time.perf_counter() - start
    results = {k: v for k, v in results.items() if k in {run_key(s["algo"], s["env"], s["seed"]) for s in specs}}

    summary_start = time.perf_counter()
    summary = summarize(results, args.algos, args.envs, args.seeds, args.final_evals, args.reps)
    timings["summary_s"] = time.perf_counter() - summary_start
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
    (out / "compare.md").write_text(table)
    plot_start = time.perf_counter()
    paths = plot(results, summary, args.algos, args.envs, args.seeds, out, args.reps)
    timings["plots_s"] = time.perf_counter() - plot_start
    total_wall = time.perf_counter() - start
    report = {
        "config": {k: v for k, v in vars(args).items() if k not in ("out", "docs_page", "docs_block", "stored_only")},
        "summary": summary,
        "runs": {key: run.to_json() for key, run in results.items()},
        "wall_s": {
            "grid": grid_wall,
            "total": total_wall,
            "runs_sum": float(sum(r.wall_s for r in results.values())),
            **timings,
        },
    }
    (out / "compare.json").write_text(json.dumps(report, indent=1, default=str))
    if args.docs_page is not None:
        update_readme(args.docs_page, table, args.docs_block)
    print()
    print(table)
    print(f"wrote {out / 'compare.json'}, {out / 'compare.md'}, " + ", ".join(str(p) for p in paths))
    print(f"wall time: grid {grid_wall:.1f} s, total {total_wall:.1f} s")
    return report


if __name__ == "__main__":
    main()
