"""
Plots of rl-zoo3 runs: ``python -m sb3_epr.zoo plot_train`` and ``all_plots``.

Both run rl-zoo3's own plot scripts (``rl_zoo3.plots.plot_train``, ``rl_zoo3.plots.all_plots``) on the log folder
unchanged, with two additions of the launcher:

- ``--save-figure PATH`` writes the figure to a file (PNG, PDF, ... from the suffix) instead of showing it, which is
  what a machine without a display needs. ``all_plots`` draws one figure per env: with several envs, PATH gets the
  env's name before its suffix (``evals-Pendulum-v1.png``).
- ``plot_train`` takes several algorithms (``--algo epr sac``) and draws them in one figure, each curve labelled with
  its algorithm and run (``EPR Pendulum-v1_1``); rl-zoo3's script takes one. ``all_plots`` already takes several
  (``--algos epr sac``).

Needs the zoo extra (``pip install "sb3_epr[zoo]"``: seaborn, scipy, pytablewriter).
"""

import argparse
import contextlib
import pathlib
from collections.abc import Iterator, Sequence
from typing import Any

from sb3_epr import zoo_scripts


def _pyplot(headless: bool) -> Any:
    """:return: ``matplotlib.pyplot``, on the Agg backend (files only) when ``headless``"""
    import matplotlib

    if headless:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@contextlib.contextmanager
def _no_show(plt: Any) -> Iterator[None]:
    """Let rl-zoo3's script end without showing its figure (the launcher saves or shows it once at the end)."""
    show = plt.show
    plt.show = lambda *args, **kwargs: None
    try:
        yield
    finally:
        plt.show = show


def _split_save_figure(argv: Sequence[str]) -> tuple[pathlib.Path | None, list[str]]:
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--save-figure", type=pathlib.Path, default=None)
    known, rest = parser.parse_known_args(argv)
    if known.save_figure is not None and not known.save_figure.suffix:
        raise ValueError(f"--save-figure {known.save_figure}: give a file name with a suffix (.png, .pdf, .svg)")
    return known.save_figure, rest


def _finish(plt: Any, figures: Sequence[Any], path: pathlib.Path | None, names: Sequence[str]) -> list[pathlib.Path]:
    if path is None:
        plt.show()
        return []
    path.parent.mkdir(parents=True, exist_ok=True)
    written = []
    for figure, name in zip(figures, names, strict=True):
        target = path if len(figures) == 1 else path.with_name(f"{path.stem}-{name}{path.suffix}")
        figure.savefig(target, dpi=100)
        written.append(target)
        print(f"Saved the figure to {target}")
    return written


def plot_train(argv: Sequence[str]) -> list[pathlib.Path]:
    """
    ``python -m sb3_epr.zoo plot_train``: rl-zoo3's ``plot_train`` for each algorithm of ``--algo``, in one figure.

    :param argv: rl-zoo3's ``plot_train`` arguments, ``--algo`` taking one or more names, and ``--save-figure PATH``
    :return: the files written (none when the figure is shown)
    :raises ValueError: when no curve could be drawn (no monitor file with enough episodes for ``--episode-window``)
    """
    from rl_zoo3.plots.plot_train import plot_train as zoo_plot_train

    path, rest = _split_save_figure(argv)
    parser = argparse.ArgumentParser("sb3_epr.zoo plot_train", add_help=False)
    parser.add_argument("-a", "--algo", nargs="+", default=[zoo_scripts.ALGO_NAME])
    known, rest = parser.parse_known_args(rest)
    plt = _pyplot(headless=path is not None)
    labelled: set[int] = set()
    for algo in known.algo:
        with _no_show(plt), zoo_scripts.script_argv("sb3_epr.zoo plot_train", ["--algo", algo, *rest]):
            zoo_plot_train()
        for line in plt.gca().get_lines():  # the curves of this algorithm: the ones not labelled yet
            if id(line) not in labelled and not line.get_label().startswith("_"):
                line.set_label(f"{algo.upper()} {line.get_label()}")
                labelled.add(id(line))
    figure = plt.gcf()
    axes = figure.gca()
    if not [line for line in axes.get_lines() if not line.get_label().startswith("_")]:
        raise ValueError(
            f"plot_train: no curve for {', '.join(known.algo)}: no run folder with a monitor file of at least "
            "--episode-window episodes (default 100; pass e.g. -w 1 for a short run)"
        )
    axes.legend()
    return _finish(plt, [figure], path, ["train"])


def all_plots(argv: Sequence[str]) -> list[pathlib.Path]:
    """
    ``python -m sb3_epr.zoo all_plots``: rl-zoo3's ``all_plots`` (its table printed, ``-o`` its pickle).

    :param argv: rl-zoo3's ``all_plots`` arguments and ``--save-figure PATH``
    :return: the files written, one per env (none when the figures are shown)
    """
    from rl_zoo3.plots.all_plots import all_plots as zoo_all_plots

    path, rest = _split_save_figure(argv)
    parser = argparse.ArgumentParser("sb3_epr.zoo all_plots", add_help=False)
    parser.add_argument("-a", "--algos", nargs="+", default=None)
    parser.add_argument("-e", "--env", nargs="+", default=None)
    known, _ = parser.parse_known_args(rest)
    if known.algos is None:
        rest = ["--algos", zoo_scripts.ALGO_NAME, *rest]
    plt = _pyplot(headless=path is not None)
    before = set(plt.get_fignums())
    with _no_show(plt), zoo_scripts.script_argv("sb3_epr.zoo all_plots", rest):
        zoo_all_plots()
    figures = [plt.figure(number) for number in plt.get_fignums() if number not in before]
    names = [str(figure.get_label()).removeprefix("Results ") for figure in figures]
    return _finish(plt, figures, path, names)
