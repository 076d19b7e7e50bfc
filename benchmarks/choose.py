"""
Apply a tuning round's rule to its stored runs: which configuration wins, and by how much.

A tuning round fixes its rule before its runs (``docs/guide/tuning.md``). This script applies that rule to the run
files (nothing is trained), so that the choice is a script's output and not a reading of tables:

- each candidate's **score** on an env is the IQM over seeds of its runs' scores (the mean of their last
  ``--final-evals`` evaluations), divided by the IQM of the baseline's runs there; its **worst seed** is its lowest
  run score divided the same way;
- the candidate with the highest mean score over the envs wins; every candidate within ``--tie`` (relative) of the
  best is tied with it, and among tied candidates the higher mean worst seed wins;
- the ``--incumbent`` (the current default) stays unless another candidate wins outright: it is ranked first among
  exact ties.

The envs are those on which the baseline and every candidate have runs; a candidate missing an env is refused.
Envs may differ in budget (steps, evaluation settings), but on one env every run shares them. A label given twice
(``--candidate X GLOB1 --candidate X GLOB2``) takes the runs of both globs, so that an env's runs can come from
another grid (a pilot's).
Until every candidate has every seed of ``--seeds`` on every env, the verdict is marked provisional.

Example (the second tuning round)::

    python -m benchmarks.choose \\
        --baseline SAC+history "benchmarks/results/final19_sac_history/runs/sac_history__HopperNoVel-v5__*.json" \\
        --candidate "TD x 0.1" "benchmarks/results/round2_td0.1/runs/epr__HopperNoVel-v5__*.json" \\
        --candidate "TD x 1.0" "benchmarks/results/round2_td1.0/runs/epr__HopperNoVel-v5__*.json" \\
        --incumbent "TD x 0.1" --seeds 0 1 2 3 4 --out benchmarks/results/choose_round2
"""

import argparse
import shlex
import statistics
import sys
from typing import Any

import numpy as np

from benchmarks.compare import publish
from benchmarks.cross_grid import check_shared_settings, load_row, row_scores
from benchmarks.protocol import FINAL_EVALS, RunResult, arguments, iqm, markdown_table

TIE = 0.05  # candidates whose mean score is within 5 % of the best are tied


def normalised(candidate: dict[str, dict[int, float]], baseline: dict[str, dict[int, float]]) -> dict[str, Any]:
    """
    One candidate's numbers: per env its IQM, the baseline's IQM, the ratio and the worst seed's ratio; their means.

    :param candidate: env -> seed -> the candidate's run score
    :param baseline: env -> seed -> the baseline's run score
    :raises ValueError: when the baseline's IQM on an env is not positive (a ratio of returns means nothing then)
    """
    per_env: dict[str, dict[str, Any]] = {}
    for env_id, seeds in candidate.items():
        reference = float(iqm(np.array(list(baseline[env_id].values()))))
        if reference <= 0:
            raise ValueError(f"the baseline's IQM on {env_id} is {reference:.1f}: scores are divided by it, so it must be > 0")
        value = float(iqm(np.array(list(seeds.values()))))
        per_env[env_id] = {
            "iqm": value,
            "baseline_iqm": reference,
            "ratio": value / reference,
            "worst_seed": min(seeds.values()),
            "worst_ratio": min(seeds.values()) / reference,
            "seeds": list(seeds),
        }
    return {
        "per_env": per_env,
        "score": statistics.fmean(cell["ratio"] for cell in per_env.values()),
        "worst": statistics.fmean(cell["worst_ratio"] for cell in per_env.values()),
    }


def choose(baseline: dict[str, dict[int, float]], candidates: dict[str, dict[str, dict[int, float]]],
           incumbent: str, tie: float = TIE, seeds: list[int] | None = None) -> dict[str, Any]:
    """
    The rule applied to run scores.

    :param baseline: env -> seed -> score of the baseline (SAC+history)
    :param candidates: label -> env -> seed -> score
    :param incumbent: the label of the current default, ranked first among exact ties
    :param tie: the relative band of the mean score inside which candidates are tied
    :param seeds: the seeds every candidate must have on every env for the verdict to be final
    :return: ``envs``, ``candidates`` (label -> :func:`normalised`), ``ranking`` (labels, the winner first),
        ``tied`` (the labels tied with the best score), ``winner``, ``complete``, ``missing`` (label -> env -> seeds)
    :raises ValueError: on an unknown incumbent, a negative tie band, or a candidate without runs on an env
    """
    if incumbent not in candidates:
        raise ValueError(f"the incumbent {incumbent!r} is not a candidate (candidates: {list(candidates)})")
    if not 0 <= tie < 1:
        raise ValueError(f"tie must be in [0, 1), got {tie}")
    envs = sorted(set(baseline).intersection(*(set(cells) for cells in candidates.values())))
    every_env = set(baseline).union(*(set(cells) for cells in candidates.values()))
    for label, cells in candidates.items():
        absent = sorted(every_env - set(cells))
        if absent:
            raise ValueError(f"candidate {label!r} has no runs on {absent}: every candidate runs on every env")
    if not envs:
        raise ValueError("the baseline and the candidates share no env")
    numbers = {label: normalised({e: cells[e] for e in envs}, baseline) for label, cells in candidates.items()}
    best = max(n["score"] for n in numbers.values())
    # a candidate is tied when its score is at least (1 - tie) of the best (scores can be negative: use the gap)
    tied = [label for label, n in numbers.items() if best - n["score"] <= tie * abs(best)]
    order = sorted(
        numbers,
        key=lambda label: (label not in tied, -numbers[label]["worst"] if label in tied else -numbers[label]["score"],
                           label != incumbent),
    )
    gaps = {label: {e: sorted(set(seeds or ()) - set(cells[e])) for e in envs} for label, cells in candidates.items()}
    missing = {label: {e: s for e, s in by_env.items() if s} for label, by_env in gaps.items() if any(by_env.values())}
    return {
        "envs": envs,
        "candidates": numbers,
        "ranking": order,
        "tied": tied,
        "winner": order[0],
        "complete": not missing,
        "missing": missing,
    }


def markdown(result: dict[str, Any], baseline_label: str, incumbent: str, tie: float, header: str) -> str:
    """The rule's table: a row per candidate in ranked order, its score and worst seed per env, then the verdict."""
    envs = result["envs"]
    rows = []
    for label in result["ranking"]:
        n = result["candidates"][label]
        cells = [
            f"{n['per_env'][e]['iqm']:.1f} ({n['per_env'][e]['ratio']:.2f}x); worst {n['per_env'][e]['worst_seed']:.1f}"
            f" ({n['per_env'][e]['worst_ratio']:.2f}x); seeds {', '.join(map(str, n['per_env'][e]['seeds']))}"
            for e in envs
        ]
        rows.append([label, *cells, f"{n['score']:.3f}", f"{n['worst']:.3f}", "yes" if label in result["tied"] else "no"])
    columns = ["candidate", *envs, f"mean IQM ÷ {baseline_label}'s", "mean worst seed ÷ it",
               f"within {tie:.0%} of the best"]
    winner = result["winner"]
    verdict = f"**Winner: {winner}**" + (" (the incumbent stays)." if winner == incumbent else f" (replaces {incumbent}).")
    if not result["complete"]:
        gaps = "; ".join(f"{label}: " + ", ".join(f"{e} seeds {', '.join(map(str, s))}" for e, s in cells.items())
                         for label, cells in result["missing"].items())
        verdict = f"**Provisional** (runs still to land: {gaps}). Leading now: {winner}."
    baselines = ", ".join(f"{e} {result['candidates'][winner]['per_env'][e]['baseline_iqm']:.1f}" for e in envs)
    return markdown_table(f"{header} {baseline_label}'s IQM: {baselines}.", columns, rows) + "\n" + verdict + "\n"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    # --seeds: the seeds every candidate needs on every env for a final verdict (none given: any seeds)
    parser = arguments(__doc__, required=("out",), seeds=None, final_evals=FINAL_EVALS, docs_page=None,
                       docs_block="choose")
    parser.add_argument("--baseline", nargs=2, action="append", required=True, metavar=("LABEL", "GLOB"),
                        help="the baseline every score is divided by: its label and a glob of run files (given"
                        " again with the same label, the runs of both globs: one env's runs can sit in another grid)")
    parser.add_argument("--candidate", nargs=2, action="append", required=True, metavar=("LABEL", "GLOB"),
                        help="a configuration: its label and a glob of run files (a label given twice: both globs)")
    parser.add_argument("--incumbent", required=True, help="the label of the current default")
    parser.add_argument("--tie", type=float, default=TIE, help="relative band of the mean score for a tie")
    return parser.parse_args(argv)


def load_rows(pairs: list[list[str]]) -> dict[str, list[RunResult]]:
    """
    Label -> runs, for (label, glob) pairs; a label given more than once takes the runs of all its globs.

    :raises ValueError: when a glob matches nothing, or one label has two runs of one env and seed
    """
    rows: dict[str, list[RunResult]] = {}
    for label, pattern in pairs:
        rows.setdefault(label, []).extend(load_row(label, pattern))
    for label, runs in rows.items():
        keys = [(run.env, run.seed) for run in runs]
        twice = sorted({key for key in keys if keys.count(key) > 1})
        if twice:
            raise ValueError(f"{label!r} has two runs of (env, seed) {twice} among its globs")
    return rows


def settings_by_env(rows: dict[str, list[RunResult]]) -> dict[str, dict[str, Any]]:
    """Env -> the steps and evaluation settings that every row's runs on it share (envs may differ in budget)."""
    envs = sorted({run.env for runs in rows.values() for run in runs})
    return {e: check_shared_settings({label: [r for r in runs if r.env == e] for label, runs in rows.items()}) for e in envs}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    baseline_labels = {label for label, _ in args.baseline}
    if len(baseline_labels) != 1:
        raise ValueError(f"one baseline, under one label: got {sorted(baseline_labels)}")
    baseline_label = baseline_labels.pop()
    if baseline_label in {label for label, _ in args.candidate}:
        raise ValueError(f"the baseline's label {baseline_label!r} is also a candidate's")
    rows = load_rows(args.baseline + args.candidate)
    settings = settings_by_env(rows)
    scores = {label: row_scores(runs, args.final_evals) for label, runs in rows.items()}
    baseline = scores.pop(baseline_label)
    result = choose(baseline, scores, args.incumbent, args.tie, args.seeds)
    command = shlex.join(argv if argv is not None else sys.argv[1:])
    budgets = ", ".join(f"{e} at {cell['steps']} env steps" for e, cell in settings.items())
    header = (
        f"The tuning rule on stored runs ({budgets}; a run's score is the mean of its last"
        f" {args.final_evals} evaluations): each cell is the candidate's IQM over seeds and its worst seed, each"
        f" divided by the baseline's IQM on that env. Command: `python -m benchmarks.choose {command}`."
    )
    table = markdown(result, baseline_label, args.incumbent, args.tie, header)
    report = {"baseline": args.baseline, "candidates": args.candidate, "incumbent": args.incumbent,
              "tie": args.tie, "seeds": args.seeds, "final_evals": args.final_evals, "result": result}
    publish(args.out, "choose", table, report, args.docs_page, args.docs_block)
    return report


if __name__ == "__main__":
    main()
