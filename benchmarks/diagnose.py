"""
Report of EPR's learning diagnostics for chosen runs: a table per run and one figure of every diagnostic over time.

    python -m benchmarks.compare --algos epr --envs HalfCheetahNoVel-v5 --seeds 0 --steps 50000 \\
        --eval-freq 5000 --eval-episodes 10 --diagnostics --out benchmarks/results/diagnose
    python -m benchmarks.diagnose benchmarks/results/diagnose/runs/*.json --out benchmarks/results/diagnose

The runs come from ``benchmarks.compare --diagnostics``: at every evaluation, sb3_epr's ``DiagnosticsCallback``
records the critic's Q bias against the discounted return obtained (on 5 deterministic episodes), and on a batch
from the buffer the contrastive accuracy, eq. 18's two terms, phi's effective rank, the gradient norms that the TD
loss and eq. 18 send into f, the twin heads' gap and the entropy coefficient (see ``sb3_epr.epr.diagnostics``).
This script prints them next to the evaluation return, and writes ``<out>/diagnose.json``, ``<out>/diagnose.md``
and ``<out>/diagnose.png``.

With ``--summary-from STEP`` the table is instead one row per grid (the folder that holds the run files), each cell
the median of a diagnostic over every record at STEP env steps or later of the grid's runs, and their range::

    python -m benchmarks.diagnose benchmarks/results/round3_final_gru/runs/*.json \
        benchmarks/results/round2_td1.0/runs/*.json --summary-from 30000 --out benchmarks/results/diagnose_round3
"""

import pathlib
import shlex
import sys
from typing import Any

import numpy as np

from benchmarks.compare import load_run, publish
from benchmarks.protocol import RunResult, arguments, markdown_table

# the columns of the table and the panels of the figure, in the order a reader checks them
METRICS: dict[str, str] = {
    "return": "evaluation return",
    "q_bias": "Q - G (counted steps)",
    "q_bias_relative": "(Q - G) / mean abs(G)",
    "q_head_gap": "abs(Q1 - Q2) on a batch",
    "q_min_gap": "mean Q - min Q over heads",
    "contrastive_accuracy": "contrastive accuracy",
    "energy_positive": "eq. 18 positive energy",
    "energy_log_partition_sq": "eq. 18 (log Z)^2",
    "phi_effective_rank": "phi effective rank",
    "phi_effective_rank_centered": "centred phi effective rank",
    "f_effective_rank": "f~ effective rank",
    "f_grad_norm_td": "norm of grad f from TD",
    "f_grad_norm_representation": "norm of grad f from eq. 18",
    "ent_coef": "entropy coefficient",
}


# the diagnostics of the summary table: the faults that the tuning rounds aim at
SUMMARY_METRICS: tuple[str, ...] = (
    "phi_effective_rank_centered",
    "f_effective_rank",
    "q_bias_relative",
    "contrastive_accuracy",
    "q_head_gap",
    "f_grad_norm_td",
    "f_grad_norm_representation",
)


def run_rows(run: RunResult) -> list[dict[str, float]]:
    """One row per diagnostics record of ``run``, with the evaluation return of the same step."""
    records = run.extra.get("diagnostics") or []
    if not records:
        raise ValueError(f"{run.algo} {run.env} seed {run.seed} has no diagnostics: run it with compare --diagnostics")
    returns = dict(zip(run.timesteps, run.mean_returns, strict=True))
    return [{"timesteps": r["timesteps"], "return": returns.get(int(r["timesteps"]), float("nan")), **r} for r in records]


def markdown(runs: dict[str, list[dict[str, float]]], header: str) -> str:
    """A table per run: one row per evaluation, one column per metric."""
    tables = [header + "\n"]
    for name, rows in runs.items():
        cells = [[str(int(row["timesteps"])), *(f"{row.get(n, float('nan')):.3g}" for n in METRICS)] for row in rows]
        tables.append(markdown_table(f"**{name}**", ["steps", *METRICS.values()], cells))
    return "\n".join(tables)


def summary(grids: dict[str, list[list[dict[str, float]]]], from_step: float) -> dict[str, dict[str, Any]]:
    """
    Per grid and diagnostic, the median, minimum and maximum over the records at ``from_step`` or later.

    :param grids: grid name -> its runs, each a list of :func:`run_rows` rows
    :param from_step: the first env step whose records count
    :return: grid name -> ``runs`` (how many), ``records`` (how many counted) and, per metric, ``(median, min, max)``
    :raises ValueError: when a grid has no record at ``from_step`` or later
    """
    result: dict[str, dict[str, Any]] = {}
    for grid, runs in grids.items():
        records = [row for rows in runs for row in rows if row["timesteps"] >= from_step]
        if not records:
            raise ValueError(f"the runs of {grid!r} have no diagnostics record at {from_step:g} env steps or later")
        cells: dict[str, Any] = {"runs": len(runs), "records": len(records)}
        for metric in SUMMARY_METRICS:
            values = np.array([row.get(metric, np.nan) for row in records], dtype=float)
            values = values[np.isfinite(values)]
            cells[metric] = (float(np.median(values)), float(values.min()), float(values.max())) if values.size else None
        result[grid] = cells
    return result


def summary_markdown(table: dict[str, dict[str, Any]], header: str) -> str:
    """The summary as one table: a row per grid, each cell ``median (min to max)``."""

    def number(x: float) -> str:
        return f"{x:.0f}" if abs(x) >= 100 else f"{x:.3g}"

    def cell(value: tuple[float, float, float] | None) -> str:
        return "n/a" if value is None else f"{number(value[0])} ({number(value[1])} to {number(value[2])})"

    rows = [[grid, str(cells["runs"]), str(cells["records"]), *(cell(cells[m]) for m in SUMMARY_METRICS)]
            for grid, cells in table.items()]
    return markdown_table(header, ["grid", "runs", "records", *(METRICS[m] for m in SUMMARY_METRICS)], rows)


def plot(runs: dict[str, list[dict[str, float]]], path: pathlib.Path) -> None:
    """Every metric against env steps, one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = 4
    rows = int(np.ceil(len(METRICS) / columns))
    fig, axes = plt.subplots(rows, columns, figsize=(4 * columns, 2.8 * rows), squeeze=False)
    for ax, (metric, title) in zip(axes.flat, METRICS.items(), strict=False):
        for name, records in runs.items():
            ax.plot([r["timesteps"] for r in records], [r.get(metric, np.nan) for r in records], marker=".", label=name)
        ax.set_title(title, fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(METRICS):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = arguments(__doc__, required=("out",), docs_page=None, docs_block="diagnose")
    parser.add_argument("runs", nargs="+", type=pathlib.Path, help="run files of benchmarks.compare --diagnostics")
    parser.add_argument("--summary-from", type=float, default=None,
                        help="the table is one row per grid: each diagnostic's median and range from this env step on")
    args = parser.parse_args(argv)
    runs: dict[str, list[dict[str, float]]] = {}
    grids: dict[str, list[list[dict[str, float]]]] = {}
    for path in args.runs:
        run = load_run(path)
        # the grid's folder (benchmarks/results/<grid>/runs/<run>.json) tells apart runs of one env and seed
        grid = path.resolve().parent.parent.name
        rows = run_rows(run)
        runs[f"{run.algo} {run.env} s{run.seed} ({grid})"] = rows
        grids.setdefault(grid, []).append(rows)
    command = shlex.join(argv if argv is not None else sys.argv[1:])
    result: dict[str, Any] = {"command": command, "runs": runs}
    if args.summary_from is None:
        header = f"Diagnostics at each evaluation. Command: `python -m benchmarks.diagnose {command}`."
        table = markdown(runs, header)
    else:
        result["summary"] = summary(grids, args.summary_from)
        header = (
            f"Diagnostics from {args.summary_from:g} env steps on, per grid: the median over every evaluation's record "
            f"of every run (min to max). Command: `python -m benchmarks.diagnose {command}`."
        )
        table = summary_markdown(result["summary"], header)
    args.out.mkdir(parents=True, exist_ok=True)
    plot(runs, args.out / "diagnose.png")
    publish(args.out, "diagnose", table, result, args.docs_page, args.docs_block, (args.out / "diagnose.png",))
    return result


if __name__ == "__main__":
    main()
