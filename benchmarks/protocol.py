"""
What every benchmark shares: one evaluation protocol, one result schema, the statistics and one curve plot.

- :class:`EvalProtocol`: deterministic evaluation every ``eval_freq`` steps over ``eval_episodes`` episodes (rl-zoo3's
  ``EvalCallback`` in ``benchmarks.compare``, :func:`evaluate` where a script steps by hand, e.g. offline); a run's
  score is its mean return over the last ``final_evals`` = 4 evaluations, as in the paper.
- :class:`RunResult`: one run (algorithm, env, seed, evaluation curve, wall time, config) and its JSON form,
  ``{"algo", "env", "seed", "timesteps", "mean_returns", "wall_s", "config", "unit", "extra"}``. Result files are
  ``{"summary": ..., "runs": {key: RunResult}}``, written by :func:`save_results`.
- :func:`iqm`, :func:`improvement_probability`, :func:`interval_estimates`: rliable's statistics (IQM, P(X > Y),
  95% stratified bootstrap CIs), vectorised.
- :func:`plot_curves`: the learning-curve figure of every script, drawn with rliable's
  ``plot_sample_efficiency_curve`` (IQM over seeds and its 95% bootstrap CI).
- :func:`markdown_table` (with :func:`interval_text`) and :func:`print_table`: the tables, in Markdown and on screen.
- :func:`write_text` / :func:`write_json`: the one way results are written (whole, then renamed into place);
  :func:`arguments`: the one argument parser, each shared option under one name.
"""

import argparse
import dataclasses
import json
import pathlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sb3_epr.common.atomic_files import atomic_write
from sb3_epr.epr.epr import PAPER_CRITIC_ENCODER_GRAD_SCALE, PAPER_CRITIC_POLICY_KWARGS

FINAL_EVALS = 4  # the paper scores a run by the mean of its last 4 evaluations


def paper_critic(**kwargs: Any) -> dict[str, Any]:
    """
    EPR's keyword arguments with the paper's critic: twin heads on one shared f (``PAPER_CRITIC_POLICY_KWARGS``,
    merged into ``policy_kwargs``) and the full TD gradient into f (``critic_encoder_grad_scale=1.0``). The
    benchmarks of the bonus, of offline learning and of speed measure this critic: Sigma needs one phi, and their
    arms must share one architecture.

    :param kwargs: EPR's other keyword arguments (``policy_kwargs`` is copied, not changed)
    """
    policy_kwargs = {**kwargs.pop("policy_kwargs", {}), **PAPER_CRITIC_POLICY_KWARGS}
    return {"critic_encoder_grad_scale": PAPER_CRITIC_ENCODER_GRAD_SCALE, **kwargs, "policy_kwargs": policy_kwargs}


@dataclass(frozen=True)
class EvalProtocol:
    """
    Deterministic evaluation every ``eval_freq`` steps over ``eval_episodes`` episodes (:func:`evaluate`); the
    score of a run is its mean return over its last :data:`FINAL_EVALS` evaluations (:func:`final_score`).

    :param eval_freq: steps (env steps online, gradient steps offline) between two evaluations
    :param eval_episodes: episodes per evaluation
    """

    eval_freq: int
    eval_episodes: int

    def learn_and_evaluate(
        self,
        learn: Callable[[int], Any],
        model: Any,
        env: Any,
        total: int,
        on_eval: Callable[[int, float, float], Any] | None = None,
    ) -> tuple[list[int], list[float], list[float]]:
        """
        This protocol where a script drives the training itself (offline gradient steps, or ``learn()`` called
        in chunks): ``learn(eval_freq)``, then one evaluation, until ``total`` steps are done.

        :param learn: trains the model for the given number of steps (it must continue, not restart, the run)
        :param model: the model to evaluate
        :param env: the evaluation env
        :param total: the steps of the run (the last evaluation is at the last multiple of ``eval_freq``)
        :param on_eval: called after each evaluation with the steps done, the mean and the std
        :return: the steps of each evaluation, the mean and the std of its return
        """
        timesteps, means, stds = [], [], []
        for done in range(self.eval_freq, total + 1, self.eval_freq):
            learn(self.eval_freq)
            mean, std = evaluate(model, env, self.eval_episodes)
            timesteps.append(done)
            means.append(mean)
            stds.append(std)
            if on_eval is not None:
                on_eval(done, mean, std)
        return timesteps, means, stds


def evaluate(model: Any, env: Any, n_episodes: int) -> tuple[float, float]:
    """
    Mean and std of the deterministic return over ``n_episodes`` (SB3's ``evaluate_policy``, with the state).

    :param model: anything with SB3's ``predict``
    :param env: the evaluation env (a gymnasium env or a VecEnv; its RNG goes on from one evaluation to the next)
    :param n_episodes: episodes to run
    :return: mean and std of the episode returns
    """
    from stable_baselines3.common.evaluation import evaluate_policy

    mean, std = evaluate_policy(model, env, n_eval_episodes=n_episodes, deterministic=True)
    return float(mean), float(std)  # type: ignore[arg-type]  # floats without return_episode_rewards


@dataclass
class RunResult:
    """
    One run of a benchmark: its evaluation curve and what produced it.

    :param algo: the algorithm (or configuration) name
    :param env: the env id
    :param seed: the seed
    :param timesteps: the steps at which it was evaluated
    :param mean_returns: the mean deterministic return of each evaluation
    :param wall_s: the wall time of the run
    :param config: the settings that must match for a stored run to be reused
    :param unit: what ``timesteps`` counts: ``"env steps"`` or ``"gradient steps"`` (offline)
    :param extra: anything else a script records (per-evaluation std, best training return, ...)
    """

    algo: str
    env: str
    seed: int
    timesteps: list[int]
    mean_returns: list[float]
    wall_s: float = float("nan")
    config: dict[str, Any] = field(default_factory=dict)
    unit: str = "env steps"
    extra: dict[str, Any] = field(default_factory=dict)

    def score(self, final_evals: int = FINAL_EVALS) -> float:
        """
        The mean return over the last ``final_evals`` evaluations.

        :param final_evals: evaluations averaged
        """
        return final_score(self.mean_returns, final_evals)

    def to_json(self) -> dict[str, Any]:
        """The JSON form (a dict of the fields)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, record: dict[str, Any]) -> "RunResult":
        """
        The run of a JSON record written by :meth:`to_json`.

        :param record: the record
        :raises ValueError: if it has keys that are not fields
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(record) - names
        if unknown:
            raise ValueError(f"Not a RunResult record: unknown keys {sorted(unknown)} (expected {sorted(names)})")
        return cls(**record)


def final_score(mean_returns: list[float] | np.ndarray, final_evals: int = FINAL_EVALS) -> float:
    """
    A run's score: its mean return over its last ``final_evals`` evaluations.

    :param mean_returns: the run's evaluations
    :param final_evals: how many of the last ones are averaged
    """
    return float(np.mean(np.asarray(mean_returns)[-final_evals:]))


def save_results(path: pathlib.Path, runs: dict[str, RunResult], summary: Any, **header: Any) -> None:
    """
    Write a result file (``header`` keys first, e.g. the script's settings); written whole, then renamed.

    :param path: the JSON file
    :param runs: run key -> run
    :param summary: the script's summary of the runs
    :param header: other top-level keys
    """
    write_json(path, {**header, "summary": summary, "runs": {key: run.to_json() for key, run in runs.items()}})


def write_text(path: pathlib.Path, text: str) -> pathlib.Path:
    """
    Write ``text`` to ``path`` atomically with :func:`sb3_epr.common.atomic_files.atomic_write` (a reader, or a run
    killed mid-write, sees the old file or the new one, never half of one).

    :param path: the file (its folder is created)
    :param text: the content
    :return: ``path``
    """
    atomic_write(path, None, lambda target: pathlib.Path(target).write_text(text))  # type: ignore[arg-type]
    return path


def write_json(path: pathlib.Path, data: Any) -> pathlib.Path:
    """
    :func:`write_text` of ``data`` as JSON (indented; what JSON cannot hold, a path say, as its ``str``).

    :param path: the JSON file
    :param data: the content
    """
    return write_text(path, json.dumps(data, indent=1, default=str) + "\n")


# The options that several scripts take, each under one name (and one meaning): name -> argparse keywords.
OPTIONS: dict[str, dict[str, Any]] = {
    "seeds": dict(nargs="+", type=int, help="seeds"),
    "steps": dict(type=int, help="env steps per run"),
    "eval_freq": dict(type=int, help="evaluate every N steps (env steps; gradient steps offline)"),
    "eval_episodes": dict(type=int, help="deterministic episodes per evaluation"),
    "final_evals": dict(type=int, help="a run's score averages its last evaluations"),
    "threads": dict(type=int, help="torch threads"),
    "device": dict(help="torch device (auto: cuda if available)"),
    "reps": dict(type=int, help="bootstrap replications"),
    "out": dict(type=pathlib.Path, help="where the results are written"),
    "docs_page": dict(type=pathlib.Path, help="copy the table into this page, between the block's markers"),
    "docs_block": dict(help="the block of --docs-page: <!-- NAME:start --> ... <!-- NAME:end -->"),
}


def arguments(description: str | None, required: tuple[str, ...] = (), **defaults: Any) -> argparse.ArgumentParser:
    """
    The argument parser of a benchmark script, with the shared options it names (:data:`OPTIONS`).

    :param description: the script's docstring (shown by ``--help``)
    :param required: shared options that the script requires (no default)
    :param defaults: option name (``eval_freq`` for ``--eval-freq``) -> its default in this script
    :return: the parser; the script adds its own options to it
    """
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    for name in required:
        parser.add_argument("--" + name.replace("_", "-"), required=True, **OPTIONS[name])
    for name, default in defaults.items():
        parser.add_argument("--" + name.replace("_", "-"), default=default, **OPTIONS[name])
    return parser


def group_runs(runs: Iterable[RunResult]) -> dict[str, list[RunResult]]:
    """
    The runs of each algorithm (configuration), in the order of first appearance.

    :param runs: runs
    :return: ``algo`` -> its runs
    """
    groups: dict[str, list[RunResult]] = {}
    for run in runs:
        groups.setdefault(run.algo, []).append(run)
    return groups


def seed_statistics(runs: list[RunResult], final_evals: int = FINAL_EVALS) -> dict[str, float]:
    """
    Over the seeds of one configuration: mean/std of the last evaluation, of the score, mean of the best one,
    mean over all evaluations (learning speed), and the mean wall time.

    :param runs: the runs of one configuration (one per seed)
    :param final_evals: evaluations averaged into a run's score
    """
    last = np.array([r.mean_returns[-1] for r in runs])
    scores = np.array([r.score(final_evals) for r in runs])
    return {
        "seeds": len(runs),
        "final_mean": float(last.mean()),
        "final_std": float(last.std()),
        "score_mean": float(scores.mean()),
        "score_std": float(scores.std()),
        "best_mean": float(np.mean([max(r.mean_returns) for r in runs])),
        "mean_over_evals": float(np.mean([np.mean(r.mean_returns) for r in runs])),
        "wall_s_mean": float(np.mean([r.wall_s for r in runs])),
    }


def print_table(rows: list[dict[str, Any]], columns: list[str], title: str = "",
                formats: dict[str, str] | None = None) -> None:
    """
    Print rows as an aligned text table (numbers with one decimal unless ``formats`` says otherwise).

    :param rows: one dict per row
    :param columns: the keys to print, in order
    :param title: printed above the table
    :param formats: column -> format spec of its floats (``".3f"``)
    """
    def text(column: str, value: Any) -> str:
        return format(value, (formats or {}).get(column, ".1f")) if isinstance(value, float) else str(value)

    cells = [[text(c, row[c]) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)] if cells else [len(c) for c in columns]
    if title:
        print(f"\n{title}")
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths, strict=True)))
    for r in cells:
        print("  ".join(v.rjust(w) for v, w in zip(r, widths, strict=True)))


# The statistics evaluated inside rliable's bootstrap. rliable's own ``metrics.aggregate_iqm`` and
# ``metrics.probability_of_improvement`` call scipy once per replication, task and time step (~0.3 ms of argument
# checking each): with 2000 replications that made the summary of a 6-algorithm grid take over a minute. These are
# the same statistics in plain numpy (vectorised over time steps and tasks); the bootstrap itself
# (``rly.get_interval_estimates``, arch's stratified bootstrap, percentile CIs) is rliable's, unchanged, and
# tests/test_compare.py checks them against rliable's functions.


def iqm(scores: np.ndarray, axis: int | None = None) -> np.ndarray:
    """
    Interquartile mean, exactly ``scipy.stats.trim_mean(scores, 0.25, axis)`` (rliable's ``aggregate_iqm`` is
    ``axis=None``: over all runs and tasks).

    :param scores: any array
    :param axis: the axis to reduce (``None``: all of them)
    """
    if axis is None:
        scores, axis = np.reshape(scores, -1), 0
    values = np.sort(scores, axis=axis)
    n = values.shape[axis]
    cut = int(0.25 * n)
    return np.mean(np.take(values, np.arange(cut, n - cut), axis=axis), axis=axis)


def improvement_probability(scores_x: np.ndarray, scores_y: np.ndarray) -> float:
    """
    rliable's ``metrics.probability_of_improvement``: P(X > Y) + P(X = Y) / 2 on each task (the Mann-Whitney U
    statistic over n_x n_y), averaged over tasks.

    :param scores_x: (runs of X, tasks)
    :param scores_y: (runs of Y, tasks)
    """
    x, y = scores_x[:, None, :], scores_y[None, :, :]
    return float(np.mean((x > y).mean(axis=(0, 1)) + 0.5 * (x == y).mean(axis=(0, 1))))


def interval_estimates(score_dict: dict[str, Any], func: Any, reps: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """
    ``rly.get_interval_estimates`` (95% stratified bootstrap, percentile), made reproducible.

    rliable's ``StratifiedBootstrap.update_indices`` draws its resamples from NumPy's *global* generator
    (``np.random.choice``), not from the ``random_state`` it is handed, so the same scores gave different CIs from
    call to call. The global generator is seeded (0) for the call and restored afterwards, so that a rerun on the
    same stored runs writes the same table.
    """
    import warnings

    from rliable import library as rly

    state = np.random.get_state()
    np.random.seed(0)
    try:
        with warnings.catch_warnings():  # arch deprecates the RandomState that rliable hands it
            warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
            return rly.get_interval_estimates(score_dict, func, reps=reps, random_state=np.random.RandomState(0))  # type: ignore[return-value]
    finally:
        np.random.set_state(state)


def iqm_intervals(cells: dict[str, np.ndarray], reps: int) -> dict[str, dict[str, Any]]:
    """
    The IQM of each label's scores on one env and its 95% stratified bootstrap CI (:func:`interval_estimates`).

    :param cells: label -> that label's scores on the env, one per seed
    :param reps: bootstrap replications
    :return: label -> ``{"iqm": float, "ci": [low, high]}``
    """

    def iqm_of_runs(x: np.ndarray) -> np.ndarray:
        return np.array([iqm(x)])

    point, interval = interval_estimates({label: scores[:, None] for label, scores in cells.items()}, iqm_of_runs, reps)
    return {label: {"iqm": float(point[label][0]), "ci": [float(v) for v in interval[label][:, 0]]} for label in cells}


def improvement_intervals(
    scores: dict[str, dict[str, dict[int, float]]], first: str, envs: list[str], reps: int
) -> dict[str, dict[str, Any]]:
    """
    rliable's probability of improvement of ``first`` over each other label, on the envs they share, with its 95%
    stratified bootstrap CI (:func:`interval_estimates`).

    rliable takes one (seeds x envs) matrix per label, so each side of a pair counts only the seeds it has on every
    shared env: while a grid is still landing, a seed that is missing on one env is left out of the pair (every
    seed counts once the grid is complete).

    :param scores: label -> env -> seed -> the score of the label's run with that seed on the env
    :param first: the label compared with the others
    :param envs: the envs, in order
    :param reps: bootstrap replications
    :return: label -> ``{"value": P(first > label), "ci": [low, high], "seeds": {first: [...], label: [...]}}``, the
        seeds each side used (labels that share no env, or no seed on every shared env, are left out)
    """

    def on_every_env(cells: dict[str, dict[int, float]], shared: list[str]) -> list[int]:
        return sorted(set.intersection(*(set(cells[e]) for e in shared)))

    pairs, used = {}, {}
    for label, cells in scores.items():
        shared = [e for e in envs if e in cells and e in scores[first]]
        if label == first or not shared:
            continue
        seeds_x, seeds_y = on_every_env(scores[first], shared), on_every_env(cells, shared)
        if seeds_x and seeds_y:
            pairs[label] = (
                np.array([[scores[first][e][seed] for e in shared] for seed in seeds_x]),
                np.array([[cells[e][seed] for e in shared] for seed in seeds_y]),
            )
            used[label] = {first: seeds_x, label: seeds_y}
    if not pairs:
        return {}
    point, interval = interval_estimates(pairs, improvement_probability, reps)
    return {
        label: {"value": float(point[label]), "ci": [float(v) for v in interval[label][:, 0]], "seeds": used[label]}
        for label in pairs
    }


def interval_text(estimate: dict[str, Any] | None, digits: int = 1) -> str:
    """
    A point estimate and its CI as a table cell, ``"-128.1 [-144.6, -107.9]"``; ``"—"`` when there is none.

    :param estimate: ``{"iqm" or "value": float, "ci": [low, high]}``
    :param digits: decimals
    """
    if estimate is None:
        return "—"
    value, (low, high) = estimate.get("iqm", estimate.get("value")), estimate["ci"]
    return f"{value:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def markdown_table(header: str, columns: list[str], rows: list[list[str]]) -> str:
    """
    The one table writer: ``header``, a blank line, then a Markdown table.

    :param header: the text above the table
    :param columns: the column titles
    :param rows: the cells of each row, as text
    """
    lines = [header, "", "| " + " | ".join(columns) + " |", "|---" * len(columns) + "|"]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows]) + "\n"


def env_steps_per_second(runs: Iterable[RunResult]) -> float | None:
    """
    The cost of a set of runs: their env steps (``config["steps"]``) over their wall time, evaluations included.

    :param runs: runs; those without a finite positive wall time or a step count are left out
    :return: steps per second, None when no run is timed
    """
    timed = [r for r in runs if np.isfinite(r.wall_s) and r.wall_s > 0 and r.config.get("steps")]
    if not timed:
        return None
    return float(sum(int(r.config["steps"]) for r in timed) / sum(r.wall_s for r in timed))


def plot_curves(
    panels: dict[str, dict[str, list[RunResult]]],
    path: pathlib.Path,
    ylabel: str = "IQM deterministic return",
    reps: int = 2000,
    references: dict[str, float] | None = None,
) -> pathlib.Path:
    """
    The learning-curve figure: one panel per key of ``panels`` (an env, say), one curve per label, the IQM over
    the label's runs at each evaluation with its 95% stratified bootstrap CI (rliable's
    ``plot_sample_efficiency_curve``). Runs of one label are cut to their shortest curve.

    :param panels: panel title -> label -> runs
    :param path: the PNG to write
    :param ylabel: the y axis label
    :param reps: bootstrap replications
    :param references: label -> a return drawn as a dashed horizontal line on every panel (a goal, the behaviour
        policy's return)
    :return: ``path``
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4), squeeze=False)
    for ax, (title, curves) in zip(axes[0], panels.items(), strict=True):
        colors = {label: f"C{index}" for index, label in enumerate(curves)}
        for label, runs in curves.items():
            if not runs:
                continue
            length = min(len(r.mean_returns) for r in runs)
            scores = np.array([r.mean_returns[:length] for r in runs])[:, None, :]  # (runs, 1 task, evaluations)
            frames = np.array(runs[0].timesteps[:length])
            point, interval = interval_estimates({label: scores}, lambda x: iqm(x.reshape(-1, x.shape[-1]), axis=0), reps)
            plot_utils.plot_sample_efficiency_curve(
                frames,
                point,
                interval,
                algorithms=[label],
                colors=colors,
                xlabel=runs[0].unit,
                ylabel=ylabel,
                labelsize="medium",
                ticklabelsize="small",
                ax=ax,
                marker="",
            )
            ax.lines[-1].set_label(f"{label} ({len(runs)} seed{'s' if len(runs) > 1 else ''})")
        for index, (label, value) in enumerate((references or {}).items()):
            ax.axhline(value, ls="--", color="gray", alpha=1.0 - 0.3 * index, label=label)
        ax.set_title(title)
        ax.legend(fontsize="small")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
