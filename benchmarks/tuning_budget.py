"""
The tuning budget: every configuration tried, in one table, read from the stored run files (nothing is trained).

The rows come from a list file, one row per line, three fields that a shell would split (quote what has spaces)::

    "round 4 screen" "three critic heads" 'benchmarks/results/round4_screen_heads3/runs/epr__*.json'

the stage (which round, and screen, finalist, pilot or test), the configuration's name, and a glob of run files
(``<grid>/runs/<key>.json``, written by ``benchmarks.compare`` or ``benchmarks.grid_queue``). A row's runs are split
by env and by their last evaluation step, so that one glob may hold several envs. Each line of the table gives the
env, the steps, the seeds, each seed's score (the mean of its last ``--final-evals`` evaluations), their IQM, the
``--params`` the runs were made with (read from the run files), and the wall time the runs took together; the last
line adds up the runs, the env steps and the wall time: the budget that the choice of EPR's defaults spent.

Example (the table of the docs' tuning page)::

    python -m benchmarks.tuning_budget --rows benchmarks/tuning_budget.txt --out benchmarks/results/tuning_budget \\
        --docs-page docs/guide/tuning.md --docs-block tuning_budget
"""

import argparse
import pathlib
import shlex
import sys
from typing import Any

import numpy as np

from benchmarks.compare import publish
from benchmarks.cross_grid import load_row
from benchmarks.protocol import FINAL_EVALS, RunResult, arguments, iqm, markdown_table

COLUMNS = ["stage", "configuration", "env", "steps", "seeds", "scores", "IQM", "`--params`", "wall time (h)"]


def read_rows(path: pathlib.Path) -> list[tuple[str, str, str]]:
    """
    The rows of a list file: (stage, configuration, glob) per line; blank lines and ``#`` comments are skipped.

    :param path: the list file
    :raises ValueError: for a line that does not split into three fields, or a repeated (stage, configuration)
    """
    rows: list[tuple[str, str, str]] = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields = shlex.split(line)
        if len(fields) != 3:
            raise ValueError(
                f"{path}:{number}: expected three fields (stage, configuration, glob of run files), got {fields}"
            )
        stage, configuration, pattern = fields
        if any((stage, configuration) == (s, c) for s, c, _ in rows):
            raise ValueError(f"{path}:{number}: the row {stage!r}, {configuration!r} is listed twice")
        rows.append((stage, configuration, pattern))
    if not rows:
        raise ValueError(f"{path} lists no row (expected lines: stage, configuration, glob of run files)")
    return rows


def run_params(run: RunResult) -> str:
    """
    The ``--params`` a run was made with, as its run file records them (empty: the defaults of its commit), each
    in double quotes where a shell needs them, as the docs write them.
    """
    params = [str(param) for param in run.config.get("params", [])]
    return " ".join(f'"{param}"' if shlex.quote(param) != param else param for param in params)


def budget_lines(
    rows: list[tuple[str, str, str]], final_evals: int = FINAL_EVALS
) -> list[dict[str, Any]]:
    """
    One line per row, env and last evaluation step: the seeds, their scores, their IQM, the params and wall time.

    :param rows: (stage, configuration, glob) per row
    :param final_evals: the evaluations averaged into a run's score
    :raises ValueError: if a row's runs of one env and step count were made with different ``--params``
    """
    lines: list[dict[str, Any]] = []
    for stage, configuration, pattern in rows:
        groups: dict[tuple[str, int], list[RunResult]] = {}
        for run in load_row(f"{stage}, {configuration}", pattern):
            groups.setdefault((run.env, int(run.timesteps[-1])), []).append(run)
        for (env, steps), runs in sorted(groups.items()):
            runs.sort(key=lambda run: run.seed)
            params = {run_params(run) for run in runs}
            if len(params) > 1:
                raise ValueError(
                    f"row {stage!r}, {configuration!r}: its {env} runs at {steps} steps were made with different "
                    f"--params {sorted(params)}; a row holds one configuration"
                )
            scores = [run.score(final_evals) for run in runs]
            lines.append({
                "stage": stage,
                "configuration": configuration,
                "env": env,
                "steps": steps,
                "seeds": [run.seed for run in runs],
                "scores": scores,
                "iqm": float(iqm(np.asarray(scores))),
                "params": params.pop(),
                "wall_s": float(sum(run.wall_s for run in runs)),
                "env_steps": steps * len(runs),
            })
    return lines


def totals(lines: list[dict[str, Any]]) -> dict[str, Any]:
    """The runs, env steps and wall time of all the lines together."""
    return {
        "runs": sum(len(line["seeds"]) for line in lines),
        "env_steps": sum(line["env_steps"] for line in lines),
        "wall_s": float(sum(line["wall_s"] for line in lines)),
    }


def markdown(lines: list[dict[str, Any]], total: dict[str, Any], header: str) -> str:
    """The table, one line per budget line and a last one of the totals."""
    table_rows = [
        [
            line["stage"],
            line["configuration"],
            line["env"],
            f"{line['steps'] // 1000}k" if line["steps"] % 1000 == 0 else str(line["steps"]),
            ", ".join(str(seed) for seed in line["seeds"]),
            ", ".join(f"{score:.1f}" for score in line["scores"]),
            f"{line['iqm']:.1f}",
            f"`{line['params']}`" if line["params"] else "none",
            f"{line['wall_s'] / 3600:.1f}",
        ]
        for line in lines
    ]
    table_rows.append([
        "**all**", "", "", f"{total['env_steps'] / 1e6:.2f}M env steps", f"{total['runs']} runs", "", "", "",
        f"{total['wall_s'] / 3600:.1f}",
    ])
    return markdown_table(header, COLUMNS, table_rows)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = arguments(__doc__, required=("out",), final_evals=FINAL_EVALS, docs_page=None, docs_block="tuning_budget")
    parser.add_argument("--rows", type=pathlib.Path, required=True,
                        help="the list file: per line a stage, a configuration's name and a glob of run files")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    rows = read_rows(args.rows)
    lines = budget_lines(rows, args.final_evals)
    total = totals(lines)
    command = shlex.join(argv if argv is not None else sys.argv[1:])
    header = (
        f"Every configuration tried: each run's score is the mean deterministic return of its last {args.final_evals}"
        " evaluations; the IQM is over the line's seeds (their mean for fewer than four); `--params` are those of"
        " `benchmarks.compare` (none: the defaults of the commit that ran them, which each run file names); the wall"
        " time adds up the line's runs, each timed beside other work. Command:"
        f" `python -m benchmarks.tuning_budget {command}`."
    )
    table = markdown(lines, total, header)
    report = {"rows": [list(row) for row in rows], "final_evals": args.final_evals, "lines": lines, "total": total}
    publish(args.out, "tuning_budget", table, report, args.docs_page, args.docs_block)
    return report


if __name__ == "__main__":
    main()
