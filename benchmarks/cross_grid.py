"""
Rows drawn from several grids' stored runs, side by side: IQM with bootstrap CIs, and P(first row > each row).

``benchmarks.compare`` compares the algorithms of one grid, which share one set of ``--params``. A variant with
other settings (EPR with ``history_length:8``, SAC on ``HistoryWrapper(horizon=8)``) is a grid of its own, in its
own folder. This script reads the run files of such grids (nothing is trained) and puts them in one table, with the
same statistics as ``compare``: per env, the IQM over seeds of each run's score (the mean of its last
``--final-evals`` evaluations) and its 95% stratified bootstrap CI; rliable's probability that the first row beats
each other row, on the envs they share; the ratio of the IQMs; env steps per second of wall time. A second table
gives the wall time the first row's runs took to reach each other row's final IQM (their trailing score, the mean
of their last ``--final-evals`` evaluations so far, read at each evaluation; runs that ``compare`` stored with
their evaluations' wall times), next to that row's own run time. The learning curves go to
``learning_curves.png``.

A row may take several globs (``--row LABEL GLOB GLOB ...``), so that one configuration's seeds stored in two
grids' folders (a third seed run by a later round, say) make one row; each glob must match a file, and no env and
seed may appear twice.

Example (the window study of ``docs/guide/pomdp_mujoco.md``)::

    python -m benchmarks.cross_grid \\
        --row "EPR, L = 8" "benchmarks/results/compare_epr_L8/runs/epr__HalfCheetahNoVel-v5__*.json" \\
        --row "EPR, L = 4" "benchmarks/results/compare_novel/runs/epr__HalfCheetahNoVel-v5__*.json" \\
        --out benchmarks/results/cross_grid_window
"""

import argparse
import glob
import math
import pathlib
import shlex
import sys
from typing import Any

import numpy as np

from benchmarks.compare import load_run, publish
from benchmarks.protocol import (
    FINAL_EVALS,
    RunResult,
    arguments,
    env_steps_per_second,
    final_score,
    improvement_intervals,
    interval_text,
    iqm_intervals,
    markdown_table,
    plot_curves,
)

# The settings two runs must share to be compared (their other settings are what a row varies)
SHARED_SETTINGS = ("steps", "eval_freq", "eval_episodes")


def load_row(label: str, *patterns: str) -> list[RunResult]:
    """
    The runs of one row: the run files (``<grid>/runs/*.json``) that the globs ``patterns`` match. Several globs
    make one row of several grids' runs, such as a configuration's seeds that two rounds ran into two folders.

    :param label: the row's name in the table
    :param patterns: one or more globs of run files; each must match at least one file
    """
    if not patterns:
        raise ValueError(f"row {label!r}: a row needs a label and at least one glob of run files")
    paths: list[str] = []
    for pattern in patterns:
        matched = sorted(glob.glob(pattern))
        if not matched:
            raise ValueError(f"row {label!r}: no run file matches {pattern!r} (expected <grid>/runs/<key>.json files)")
        paths.extend(matched)
    runs = [load_run(pathlib.Path(path)) for path in paths]
    seen: set[tuple[str, int]] = set()
    for run in runs:
        if (run.env, run.seed) in seen:
            raise ValueError(f"row {label!r}: two runs of {run.env} with seed {run.seed} match {list(patterns)!r}")
        seen.add((run.env, run.seed))
    return runs


def check_shared_settings(rows: dict[str, list[RunResult]]) -> dict[str, Any]:
    """
    The settings of :data:`SHARED_SETTINGS` that every run of every row has in common.

    :raises ValueError: naming the row, the setting and both values, when two runs differ
    """
    reference: dict[str, Any] = {}
    first_label: dict[str, str] = {}
    for label, runs in rows.items():
        for run in runs:
            for name in SHARED_SETTINGS:
                value = run.config.get(name)
                if name not in reference:
                    reference[name], first_label[name] = value, label
                elif value != reference[name]:
                    raise ValueError(
                        f"row {label!r} has a run ({run.env}, seed {run.seed}) with {name}={value}, but row"
                        f" {first_label[name]!r} has {name}={reference[name]}: rows must share {SHARED_SETTINGS}"
                    )
    return reference


def row_scores(runs: list[RunResult], final_evals: int) -> dict[str, dict[int, float]]:
    """Env id -> seed -> the score of the row's run with that seed on the env (seeds in order)."""
    scores: dict[str, dict[int, float]] = {}
    for run in sorted(runs, key=lambda r: r.seed):
        scores.setdefault(run.env, {})[run.seed] = final_score(run.mean_returns, final_evals)
    return scores


def time_to_score(run: RunResult, target: float, final_evals: int) -> float | None:
    """
    Wall seconds from the run's start until its trailing score (the mean of its last ``final_evals`` evaluations
    so far) first reaches ``target``: ``math.inf`` if it never does, None if the run file has no evaluation wall
    times (``extra["eval_wall_s"]``, written by ``compare``).

    :param run: the run
    :param target: the return to reach
    :param final_evals: evaluations in the trailing score
    """
    times = run.extra.get("eval_wall_s")
    if not times:
        return None
    returns = np.asarray(run.mean_returns, dtype=float)
    for k in range(final_evals - 1, len(returns)):
        if returns[k - final_evals + 1 : k + 1].mean() >= target:
            return float(times[k])
    return math.inf


def times_to_scores(rows: dict[str, list[RunResult]], per_env: dict[str, dict[str, Any]],
                    final_evals: int) -> dict[str, dict[str, Any]]:
    """
    Label -> env -> the first row's wall time to that row's final IQM: ``target`` (the IQM), ``times`` (per seed of
    the first row; inf: never reached), ``median`` (over seeds, inf if half or more never reached it), ``reached``,
    and ``row_wall_s`` (the median wall time of that row's runs). Only where every run of the first row on the env
    has evaluation wall times.
    """
    first = next(iter(rows))
    table: dict[str, dict[str, Any]] = {}
    for label, runs in list(rows.items())[1:]:
        for env_id, cells in per_env.items():
            ours = [run for run in rows[first] if run.env == env_id]
            theirs = [run for run in runs if run.env == env_id]
            if label not in cells or not ours or not theirs:
                continue
            target = cells[label]["iqm"]
            found = [time_to_score(run, target, final_evals) for run in sorted(ours, key=lambda r: r.seed)]
            times = [t for t in found if t is not None]
            if len(times) < len(found):
                continue
            table.setdefault(label, {})[env_id] = {
                "target": target,
                "times": times,
                "median": float(np.median(times)),
                "reached": sum(math.isfinite(t) for t in times),
                "row_wall_s": float(np.median([run.wall_s for run in theirs])),
            }
    return table


def summarize(rows: dict[str, list[RunResult]], final_evals: int = FINAL_EVALS, reps: int = 2000) -> dict[str, Any]:
    """
    The table's numbers.

    :param rows: label -> runs; the first row is the one compared against the others
    :param final_evals: evaluations averaged into a run's score
    :param reps: bootstrap replications
    :return: ``envs``, ``per_env`` (env -> label -> iqm, ci, seeds), ``probability_of_improvement`` (label -> P(first
        row > that row, and the seeds each side used: while a grid is landing, those it has on every env),
        ``iqm_ratio`` (label -> env -> the first row's IQM over that row's, None unless both are
        positive), ``steps_per_second``, ``scores``
    """
    settings = check_shared_settings(rows)
    scores = {label: row_scores(runs, final_evals) for label, runs in rows.items()}
    envs = sorted({env_id for cells in scores.values() for env_id in cells})

    per_env: dict[str, dict[str, Any]] = {}
    for env_id in envs:
        cells = {label: s[env_id] for label, s in scores.items() if env_id in s}
        intervals = iqm_intervals({label: np.array(list(cell.values())) for label, cell in cells.items()}, reps)
        per_env[env_id] = {label: {**interval, "seeds": list(cells[label])} for label, interval in intervals.items()}

    first = next(iter(rows))
    probability = improvement_intervals(scores, first, envs, reps)
    # a ratio of returns means something only where both are positive (None otherwise)
    ratios = {
        label: {
            e: per_env[e][first]["iqm"] / per_env[e][label]["iqm"]
            if per_env[e][first]["iqm"] > 0 and per_env[e][label]["iqm"] > 0
            else None
            for e in envs
            if e in scores[label] and e in scores[first]
        }
        for label in probability
    }

    speeds = {label: env_steps_per_second(runs) for label, runs in rows.items()}
    steps_per_second = {label: speed for label, speed in speeds.items() if speed is not None}
    return {
        "first": first,
        "settings": settings,
        "envs": envs,
        "per_env": per_env,
        "probability_of_improvement": probability,
        "iqm_ratio": ratios,
        "steps_per_second": steps_per_second,
        "time_to_score": times_to_scores(rows, per_env, final_evals),
        "scores": {label: {e: list(s.values()) for e, s in cells.items()} for label, cells in scores.items()},
    }


def markdown(summary: dict[str, Any], header: str) -> str:
    """The table in Markdown: a row per label, a column per env, then P(first > row), the IQM ratio and the cost."""
    first, envs = summary["first"], summary["envs"]
    rows = []
    for label in summary["scores"]:
        cells = [summary["per_env"][env_id].get(label) for env_id in envs]
        seed_lists = {env_id: cell["seeds"] for env_id, cell in zip(envs, cells, strict=True) if cell is not None}
        if len({tuple(seeds) for seeds in seed_lists.values()}) == 1:
            seeds_text = ", ".join(map(str, next(iter(seed_lists.values()))))
        else:  # a grid still landing: the seeds of each env
            seeds_text = "; ".join(f"{env_id}: {', '.join(map(str, seeds))}" for env_id, seeds in seed_lists.items())
        ratio = summary["iqm_ratio"].get(label)
        ratio_text = "—" if ratio is None else "; ".join("n/a (IQM ≤ 0)" if v is None else f"{v:.2f}x" for v in ratio.values())
        speed = summary["steps_per_second"].get(label)
        rows.append([
            label,
            *map(interval_text, cells),
            seeds_text,
            interval_text(summary["probability_of_improvement"].get(label), 2),
            ratio_text,
            "—" if speed is None else f"{speed:.1f}",
        ])  # fmt: skip
    columns = ["row", *envs, "seeds", f"P({first} > row)", f"{first} ÷ row (IQM)", "env steps/s"]
    uneven: dict[str, list[int]] = {}  # the sides of P whose seeds are fewer than those of their IQM cells
    for estimate in summary["probability_of_improvement"].values():
        for side, seeds in estimate["seeds"].items():
            if any(cell.get(side) is not None and cell[side]["seeds"] != seeds for cell in summary["per_env"].values()):
                uneven.setdefault(side, seeds)
    if uneven:
        used = "; ".join(f"{label}: {', '.join(map(str, seeds))}" for label, seeds in uneven.items())
        header += f" Not every seed has landed on every env: the P column counts a row's seeds on every env only ({used})."
    return markdown_table(header, columns, rows)


def time_markdown(summary: dict[str, Any], final_evals: int) -> str | None:
    """The time-to-score table in Markdown (None when no row has one)."""
    first, times = summary["first"], summary["time_to_score"]
    rows = []
    for label, cells in times.items():
        for env_id, cell in cells.items():
            median = cell["median"]
            rows.append([
                label,
                env_id,
                f"{cell['target']:.1f}",
                "not reached" if not math.isfinite(median) else f"{median:.0f}",
                f"{cell['reached']} of {len(cell['times'])}",
                f"{cell['row_wall_s']:.0f}",
                "—" if not math.isfinite(median) else f"{median / cell['row_wall_s']:.2f}",
            ])  # fmt: skip
    if not rows:
        return None
    header = (
        f"Wall time (s) until {first}'s trailing score (the mean of its last {final_evals} evaluations so far) first"
        f" reaches each row's final IQM, median over {first}'s seeds (the end of the training episode during which"
        " that evaluation ran), next to the median wall time of the row's own runs. Wall times depend on the"
        " machine's load: compare runs that ran side by side."
    )
    columns = ["row", "env", "row's final IQM", f"{first}'s time to it (s)", f"{first}'s seeds that reach it",
               "row's run time (s)", "ratio"]
    return markdown_table(header, columns, rows)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = arguments(__doc__, required=("out",), final_evals=FINAL_EVALS, reps=2000, docs_page=None, docs_block="cross_grid")
    parser.add_argument("--row", nargs="+", action="append", required=True, metavar=("LABEL", "GLOB"),
                        help="a row: its label and one or more globs of run files (several: one row from several"
                             " grids); the first row is compared to the others")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    labels = [label for label, *_ in args.row]
    if len(set(labels)) != len(labels):
        raise ValueError(f"row labels must differ, got {labels}")
    rows = {label: load_row(label, *patterns) for label, *patterns in args.row}
    summary = summarize(rows, args.final_evals, args.reps)
    command = shlex.join(argv if argv is not None else sys.argv[1:])  # quoted: it pastes back into a shell
    settings = summary["settings"]
    header = (
        f"IQM over seeds [95% stratified bootstrap CI] of the mean deterministic return of the last {args.final_evals}"
        f" evaluations ({settings['eval_episodes']} episodes every {settings['eval_freq']} steps), after"
        f" {settings['steps']} env steps; the rows' stored runs, from their grids. Command: `python -m"
        f" benchmarks.cross_grid {command}`."
    )
    table = markdown(summary, header)
    times = time_markdown(summary, args.final_evals)
    if times is not None:
        table = f"{table}\n\n{times}"
    panels = {e: {label: [run for run in runs if run.env == e] for label, runs in rows.items()} for e in summary["envs"]}
    plot_curves(panels, args.out / "learning_curves.png", reps=args.reps)
    globs = {label: patterns for label, *patterns in args.row}
    report = {"rows": globs, "final_evals": args.final_evals, "reps": args.reps, "summary": summary}
    publish(args.out, "cross_grid", table, report, args.docs_page, args.docs_block, (args.out / "learning_curves.png",))
    return report


if __name__ == "__main__":
    main()
