"""
The test grid's targets, read from the stored run files (nothing is trained): does EPR beat the baselines by the
margins it is asked to, on the test envs?

Each target compares EPR's runs with a baseline's runs of the same protocol (``benchmarks.cross_grid`` checks that
the steps and the evaluation protocol match). A run's score is the mean of its last ``--final-evals``
evaluations; an IQM is over the seeds that have landed. The targets:

- on each POMDP env, EPR's IQM ≥ a multiple of SAC+history's (``--history-multiple ENV=X``; by default 1.5 on
  ``HalfCheetahNoVel-v5`` and 1 on ``Walker2dNoVel-v5``);
- on ``--sequence-env`` (``HalfCheetahNoVel-v5``), EPR's IQM ≥ the best of SAC+GRU's and SAC+Transformer's;
- over the POMDP envs, P(EPR > each baseline) ≥ ``--min-probability`` (0.6), rliable's probability of
  improvement;
- on each POMDP env, EPR's worst seed ≥ SAC+history's worst seed;
- on the MDP env (the runs of ``--epr-mdp`` and ``--sac``), EPR's IQM ≥ SAC's.

Each baseline counts at the better of its settings: give its option more than once (``--history GLOB
[GLOB ...] --history GLOB ...``), one occurrence per setting (such as rl-zoo3's and the shared settings of EPR's
defaults), and on each env the setting with the higher IQM is the baseline there; the header names the setting
chosen on each env. One occurrence of an option is one setting, whose globs may name several grids' runs.

Each line says the threshold, the measured value, and "met" or by how much it is missed (a share of the threshold
for returns, a difference for probabilities). While a grid is landing (fewer than ``--expected-seeds`` of EPR's
runs on an env, or fewer of a baseline's setting on an env that another of its settings has), the header says
that the verdicts are provisional and names the seeds that have landed.

Example (the fourth tuning round's test grid on the docs' tuning page)::

    python -m benchmarks.targets --epr 'benchmarks/results/round4_test_novel/runs/epr__*.json' \\
        --epr-mdp 'benchmarks/results/round4_test_mdp/runs/epr__*.json' \\
        --out benchmarks/results/targets_round4 --docs-page docs/guide/tuning.md --docs-block round4_targets
"""

import argparse
import pathlib
import shlex
import sys
from typing import Any

import numpy as np

from benchmarks.compare import publish
from benchmarks.cross_grid import check_shared_settings, load_row, row_scores
from benchmarks.protocol import FINAL_EVALS, RunResult, arguments, improvement_intervals, iqm, markdown_table

RESULTS = "benchmarks/results"
BASELINES = {
    "SAC+history": f"{RESULTS}/compare_novel/runs/sac_history__*.json",
    "SAC+GRU": f"{RESULTS}/compare_novel/runs/sac_gru__*.json",
    "SAC+Transformer": f"{RESULTS}/compare_novel/runs/sac_transformer__*.json",
}
SAC_MDP = f"{RESULTS}/compare_mdp/runs/sac__*.json"
SEQUENCE_BASELINES = ("SAC+GRU", "SAC+Transformer")


def option_dest(label: str) -> str:
    """The option (and ``argparse`` attribute) that names a baseline's runs: ``SAC+GRU`` -> ``gru``."""
    return label.lower().replace("sac+", "")


def verdict(measured: float, threshold: float, relative: bool) -> str:
    """
    "met", or how far ``measured`` falls short of ``threshold``: a share of it (``relative``; returns) or the
    difference (probabilities).
    """
    if measured >= threshold:
        return "met"
    if relative and threshold > 0:
        return f"missed by {100 * (threshold - measured) / threshold:.0f} %"
    return f"missed by {threshold - measured:.2f}"


def targets(
    epr: dict[str, dict[int, float]],
    baselines: dict[str, dict[str, dict[int, float]]],
    epr_mdp: dict[str, dict[int, float]] | None,
    sac_mdp: dict[str, dict[int, float]] | None,
    history_multiples: dict[str, float],
    sequence_env: str,
    min_probability: float,
    reps: int,
) -> list[dict[str, Any]]:
    """
    The targets' lines.

    :param epr: env -> seed -> score, EPR's POMDP runs
    :param baselines: ``SAC+history``, ``SAC+GRU``, ``SAC+Transformer`` -> env -> seed -> score
    :param epr_mdp: EPR's runs on the MDP env (None: no MDP line)
    :param sac_mdp: SAC's runs on the MDP env
    :param history_multiples: POMDP env -> the multiple of SAC+history's IQM that EPR's must reach
    :param sequence_env: the env where EPR's IQM must reach the best of the sequence baselines
    :param min_probability: the probability of improvement each baseline must be beaten with
    :param reps: bootstrap replications of the probabilities' CIs
    :return: one dict per target: ``target``, ``threshold``, ``measured``, ``verdict``, ``met``
    """
    history = baselines["SAC+history"]
    for env_id in history_multiples:
        for label, cells in [("EPR", epr), ("SAC+history", history)]:
            if env_id not in cells:
                raise ValueError(f"{label} has no run on {env_id} (the POMDP envs of --history-multiple)")
    lines: list[dict[str, Any]] = []

    def add(target: str, threshold: float, measured: float, relative: bool, text: str) -> None:
        lines.append({"target": target, "threshold": threshold, "measured": measured, "measured_text": text,
                      "verdict": verdict(measured, threshold, relative), "met": bool(measured >= threshold)})

    def iqm_of(cells: dict[int, float]) -> float:
        return float(iqm(np.array(list(cells.values()))))

    for env_id, multiple in history_multiples.items():
        ours, theirs = iqm_of(epr[env_id]), iqm_of(history[env_id])
        ratio = f", {ours / theirs:.2f}x" if theirs > 0 else ""
        threshold = multiple * theirs
        add(f"`{env_id}`: IQM ≥ {multiple:g}x SAC+history's {theirs:.1f} (= {threshold:.1f})", threshold, ours, True,
            f"{ours:.1f}{ratio}")
    sequence = {label: iqm_of(baselines[label][sequence_env]) for label in SEQUENCE_BASELINES
                if sequence_env in baselines[label]}
    if sequence:
        best = max(sequence, key=lambda label: sequence[label])
        ours = iqm_of(epr[sequence_env])
        ratios = ", ".join(f"{ours / value:.2f}x {label}" for label, value in sequence.items() if value > 0)
        add(f"`{sequence_env}`: IQM ≥ the best of {' and '.join(sequence)} ({best}, {sequence[best]:.1f})",
            sequence[best], ours, True, f"{ours:.1f}, {ratios}")
    envs = list(history_multiples)
    scores = {"EPR": {e: epr[e] for e in envs}, **{
        label: {e: cells[e] for e in envs if e in cells} for label, cells in baselines.items()}}
    probabilities = improvement_intervals(scores, "EPR", envs, reps)
    for label in baselines:
        if label in probabilities:
            estimate = probabilities[label]
            low, high = estimate["ci"]
            add(f"P(EPR > {label}) over {', '.join(f'`{e}`' for e in envs)} ≥ {min_probability:g}", min_probability,
                estimate["value"], False, f"{estimate['value']:.2f} [{low:.2f}, {high:.2f}]")
    for env_id in history_multiples:
        ours, theirs = min(epr[env_id].values()), min(history[env_id].values())
        add(f"worst seed ≥ SAC+history's worst, `{env_id}` ({theirs:.1f})", theirs, ours, True, f"{ours:.1f}")
    if epr_mdp is not None and sac_mdp is not None:
        for env_id in sorted(set(epr_mdp) & set(sac_mdp)):
            ours, theirs = iqm_of(epr_mdp[env_id]), iqm_of(sac_mdp[env_id])
            mdp = improvement_intervals({"EPR": {env_id: epr_mdp[env_id]}, "SAC": {env_id: sac_mdp[env_id]}},
                                        "EPR", [env_id], reps)["SAC"]
            ratio = f", {ours / theirs:.2f}x" if theirs > 0 else ""
            add(f"`{env_id}`: IQM ≥ SAC's ({theirs:.1f})", theirs, ours, True,
                f"{ours:.1f}{ratio}; P(EPR > SAC) = {mdp['value']:.2f} [{mdp['ci'][0]:.2f}, {mdp['ci'][1]:.2f}]")
    return lines


def setting_name(patterns: list[str]) -> str:
    """A setting's name in the report: the grid folders (``<grid>/runs/*.json``) of its globs."""
    grids = [pathlib.PurePath(pattern).parent.parent.name or pattern for pattern in patterns]
    return " + ".join(dict.fromkeys(grids))


def better_setting(
    settings: dict[str, dict[str, dict[int, float]]],
) -> tuple[dict[str, dict[int, float]], dict[str, str]]:
    """
    A baseline at the better of its settings: on each env, the runs of the setting with the higher IQM there (the
    first setting given on a tie).

    :param settings: setting name -> env -> seed -> score
    :return: env -> seed -> score of the chosen setting, and env -> the chosen setting's name
    """
    chosen: dict[str, dict[int, float]] = {}
    names: dict[str, str] = {}
    for name, cells in settings.items():
        for env_id, seeds in cells.items():
            if env_id not in chosen or iqm(np.array(list(seeds.values()))) > iqm(np.array(list(chosen[env_id].values()))):
                chosen[env_id], names[env_id] = seeds, name
    return chosen, names


def load_settings(label: str, occurrences: list[list[str]]) -> dict[str, list[RunResult]]:
    """
    The runs of each setting of a baseline, one per occurrence of its option, named by :func:`setting_name`.

    :raises ValueError: when two occurrences have the same name (the settings must lie in different grid folders)
    """
    settings: dict[str, list[RunResult]] = {}
    for patterns in occurrences:
        name = setting_name(patterns)
        if name in settings:
            raise ValueError(f"{label}: two settings read the same grid folders ({name}); give each setting its own")
        settings[name] = load_row(f"{label} ({name})", *patterns)
    return settings


def setting_rows(label: str, settings: dict[str, list[RunResult]]) -> dict[str, list[RunResult]]:
    """A baseline's settings as rows for :func:`~benchmarks.cross_grid.check_shared_settings`, ``"<label> (<name>)"``."""
    return {f"{label} ({name})": runs for name, runs in settings.items()}


def baseline_scores(
    label: str, settings: dict[str, list[RunResult]], final_evals: int, expected_seeds: int
) -> tuple[dict[str, dict[int, float]], dict[str, str], list[str]]:
    """
    A baseline's scores at the better of its settings (:func:`better_setting`), the setting chosen on each env, and
    its settings still landing (:func:`landing`).

    :param settings: setting name -> its runs (:func:`load_settings`)
    """
    scores = {name: row_scores(runs, final_evals) for name, runs in settings.items()}
    chosen, names = better_setting(scores)
    return chosen, names, landing(label, scores, expected_seeds)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = arguments(__doc__, required=("out",), final_evals=FINAL_EVALS, reps=2000, docs_page=None, docs_block="targets")
    parser.add_argument("--epr", required=True, help="a glob of EPR's run files on the POMDP test envs")
    parser.add_argument("--epr-mdp", default=None, help="a glob of EPR's run files on the MDP env")
    for label, pattern in BASELINES.items():
        help_text = f"globs of {label}'s run files, one setting per occurrence (default: {pattern})"
        parser.add_argument("--" + option_dest(label), nargs="+", action="append", metavar="GLOB", help=help_text)
    parser.add_argument("--sac", nargs="+", action="append", metavar="GLOB",
                        help=f"globs of SAC's run files on the MDP env, one setting per occurrence (default: {SAC_MDP})")
    parser.add_argument("--history-multiple", nargs="+", default=["HalfCheetahNoVel-v5=1.5", "Walker2dNoVel-v5=1"],
                        metavar="ENV=X", help="the POMDP envs, each with the multiple of SAC+history's IQM to reach")
    parser.add_argument("--sequence-env", default="HalfCheetahNoVel-v5",
                        help="the env where EPR must reach the best of SAC+GRU and SAC+Transformer")
    parser.add_argument("--min-probability", type=float, default=0.6)
    parser.add_argument("--expected-seeds", type=int, default=5,
                        help="the seeds of a complete grid: with fewer landed on an env, the verdicts are provisional")
    args = parser.parse_args(argv)
    defaults = {option_dest(label): pattern for label, pattern in BASELINES.items()} | {"sac": SAC_MDP}
    for dest, pattern in defaults.items():
        if getattr(args, dest) is None:  # an appending option cannot take a default of its own
            setattr(args, dest, [[pattern]])
    return args


def history_multiples(pairs: list[str]) -> dict[str, float]:
    """``ENV=X`` pairs -> env -> X, refusing a pair without ``=`` or with a multiple that is not a number > 0."""
    multiples: dict[str, float] = {}
    for pair in pairs:
        env_id, sep, value = pair.partition("=")
        try:
            multiple = float(value)
        except ValueError:
            multiple = float("nan")
        if not sep or not env_id or not multiple > 0:
            raise ValueError(
                f"--history-multiple takes ENV=X with X a number > 0 (e.g. HalfCheetahNoVel-v5=1.5), got {pair!r}"
            )
        multiples[env_id] = multiple
    return multiples


def seeds_text(label: str, cells: dict[str, dict[int, float]]) -> str:
    """The seeds that have landed on each env, ``"EPR: A-v0 0, 1; B-v0 0"``."""
    return f"{label}: " + "; ".join(f"{e} {', '.join(map(str, seeds))}" for e, seeds in sorted(cells.items()))


def landing(label: str, settings: dict[str, dict[str, dict[int, float]]], expected_seeds: int) -> list[str]:
    """
    A baseline's settings that are still landing: fewer than ``expected_seeds`` seeds on an env that any of its
    settings has, as ``"SAC+history (grid): A-v0 0, 1"`` (empty when every setting is complete).
    """
    envs = sorted({env_id for cells in settings.values() for env_id in cells})
    incomplete = []
    for name, cells in settings.items():
        short = {env_id: cells.get(env_id, {}) for env_id in envs if len(cells.get(env_id, {})) < expected_seeds}
        if short:
            seeds = "; ".join(f"{env_id} {', '.join(map(str, seeds)) or 'none'}" for env_id, seeds in short.items())
            incomplete.append(f"{label} ({name}): {seeds}")
    return incomplete


def settings_text(chosen: dict[str, dict[str, str]], several: set[str]) -> str:
    """
    The header's sentence on the baselines given more than one setting (``several``): which one counts on each env
    (empty when every baseline has one).
    """
    parts = [f"{label} {', '.join(f'{env_id}: {name}' for env_id, name in sorted(names.items()))}"
             for label, names in chosen.items() if label in several]
    return f" Each baseline at the better of its settings, by IQM on each env: {'; '.join(parts)}." if parts else ""


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    multiples = history_multiples(args.history_multiple)
    pomdp = {"EPR": load_row("EPR", args.epr)}
    settings = {label: load_settings(label, getattr(args, option_dest(label))) for label in BASELINES}
    check_shared_settings(pomdp | {row: runs for label, by_name in settings.items()
                                   for row, runs in setting_rows(label, by_name).items()})
    scores = {"EPR": row_scores(pomdp["EPR"], args.final_evals)}
    chosen: dict[str, dict[str, str]] = {}
    baselines_landing: list[str] = []
    for label, by_name in settings.items():
        scores[label], chosen[label], still = baseline_scores(label, by_name, args.final_evals, args.expected_seeds)
        baselines_landing += still
    mdp_scores = None
    if args.epr_mdp is not None:
        epr_mdp = load_row("EPR (MDP)", args.epr_mdp)
        settings["SAC"] = load_settings("SAC", args.sac)
        check_shared_settings({"EPR": epr_mdp} | setting_rows("SAC", settings["SAC"]))
        sac, chosen["SAC"], still = baseline_scores("SAC", settings["SAC"], args.final_evals, args.expected_seeds)
        baselines_landing += still
        mdp_scores = {"EPR": row_scores(epr_mdp, args.final_evals), "SAC": sac}
    several = {label for label, by_name in settings.items() if len(by_name) > 1}
    lines = targets(
        scores["EPR"], {label: scores[label] for label in BASELINES},
        None if mdp_scores is None else mdp_scores["EPR"], None if mdp_scores is None else mdp_scores["SAC"],
        multiples, args.sequence_env, args.min_probability, args.reps,
    )  # fmt: skip
    command = shlex.join(argv if argv is not None else sys.argv[1:])
    landed = [seeds_text("EPR", scores["EPR"])]
    if mdp_scores is not None:
        landed.append(seeds_text("EPR (MDP)", mdp_scores["EPR"]))
    met = sum(line["met"] for line in lines)
    counts = [len(cells) for grid in [scores["EPR"], *([] if mdp_scores is None else [mdp_scores["EPR"]])]
              for cells in grid.values()]
    epr_landing = min(counts) < args.expected_seeds
    provisional = epr_landing or bool(baselines_landing)
    expected = args.expected_seeds * len(counts)
    reasons = [f"{sum(counts)} of {expected} EPR runs landed"] if epr_landing else []
    if baselines_landing:
        reasons.append(f"baselines still landing: {'; '.join(baselines_landing)}")
    status = f"provisional, {'; '.join(reasons)}" if provisional else "complete"
    header = (
        f"The test grid's targets ({status}): {met} of {len(lines)} met. A run's score is the mean of its last"
        f" {args.final_evals} evaluations; IQMs over the seeds landed ({'; '.join(landed)})."
        f"{settings_text(chosen, several)} Command: `python -m benchmarks.targets {command}`."
    )
    rows = [[line["target"], line["measured_text"], line["verdict"]] for line in lines]
    table = markdown_table(header, ["target", "measured", "verdict"], rows)
    report = {"args": vars(args) | {"out": str(args.out), "docs_page": str(args.docs_page)}, "met": met,
              "provisional": provisional, "lines": lines, "settings": chosen}
    publish(args.out, "targets", table, report, args.docs_page, args.docs_block)
    return report


if __name__ == "__main__":
    main()
