"""
rl-zoo3 launcher for EPR.

    python -m sb3_epr.zoo train           --algo epr --env Pendulum-v1 [any rl-zoo3 train flag]
    python -m sb3_epr.zoo enjoy           --algo epr --env Pendulum-v1 -f logs [any rl-zoo3 enjoy flag]
    python -m sb3_epr.zoo optimize        --algo epr --env Pendulum-v1 --n-trials 20 [--storage URL --study-name NAME]
    python -m sb3_epr.zoo record_video    --algo epr --env Pendulum-v1 -f logs -n 1000
    python -m sb3_epr.zoo record_training --algo epr --env Pendulum-v1 -f logs -n 500
    python -m sb3_epr.zoo push_to_hub     --algo epr --env Pendulum-v1 -f logs -orga USER [--no-upload] [--local-cache]
    python -m sb3_epr.zoo load_from_hub   --algo epr --env Pendulum-v1 -f logs -orga USER
    python -m sb3_epr.zoo plot_train      --algo epr sac --env Pendulum-v1 -f logs [--save-figure train.png]
    python -m sb3_epr.zoo all_plots       --algos epr sac --env Pendulum-v1 -f logs [--save-figure evals.png]

(also installed as the console script ``sb3-epr-zoo``; ``python -m sb3_epr.zoo --help`` lists the commands). Before
handing over to rl-zoo3's own script, it

- imports :mod:`sb3_epr`, which registers the package's env ids (and rl-zoo3's classic ``NoVel`` ids);
- registers :class:`sb3_epr.EPR` as ``rl_zoo3.ALGOS["epr"]``, and its Optuna sampler and converter
  (:mod:`sb3_epr.hyperparams`) as ``rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER["epr"]`` and
  ``HYPERPARAMS_CONVERTER["epr"]``;
- for ``train``/``optimize`` with ``--algo epr`` and no ``--conf-file``, points rl-zoo3 at the shipped
  ``zoo_configs/epr.yml`` (rl-zoo3 ships no ``epr.yml``);
- resolves ``--conf-file NAME`` to a shipped config when ``NAME`` is not a file: ``epr_paper``, ``epr_paper.yml``,
  ``zoo_configs/epr_paper.yml`` and ``benchmark/sac`` all name files of :data:`CONFIG_DIR`, from any directory;
- ``optimize`` is ``train --optimize-hyperparameters``;
- for the commands that render (``record_video``, ``record_training``, ``push_to_hub``) on Linux, sets
  ``MUJOCO_GL=egl`` (headless) when it is unset.

``train``, ``enjoy``, ``optimize`` and ``record_video`` run rl-zoo3's scripts unchanged, and so do ``plot_train`` and
``all_plots`` (the launcher adds ``--save-figure PATH``, and ``plot_train`` takes several algorithms and draws them in
one figure). ``record_training``, ``push_to_hub`` and ``load_from_hub`` take rl-zoo3's arguments but run this
package's versions (:mod:`sb3_epr.videos`, :mod:`sb3_epr.hub`): rl-zoo3's call a system ``ffmpeg`` and a
``python -m rl_zoo3.record_video`` that does not know EPR, and write a model card for any algorithm.
Every other algorithm of rl-zoo3 works through the launcher as it does through ``python -m rl_zoo3.train``.
"""

import argparse
import os
import pathlib
import sys
import warnings
from collections.abc import Callable, Sequence
from typing import Any

try:
    import optuna  # noqa: F401  (rl-zoo3 needs it too)
    import rl_zoo3
    from rl_zoo3 import hyperparams_opt

    with warnings.catch_warnings():
        # rl-zoo3 registers its classic NoVel ids again, over sb3_epr's identical ones
        warnings.filterwarnings("ignore", message=".*Overriding environment .*NoVel.* already in registry")
        import rl_zoo3.import_envs
except ModuleNotFoundError as error:  # pragma: no cover (the tests install the zoo extra)
    raise ImportError(
        f'The rl-zoo3 launcher needs the zoo extra ({error.name} is missing): pip install "sb3_epr[zoo]"'
    ) from error

from sb3_epr import EPR
from sb3_epr.hyperparams import convert_epr_params, sample_epr_params
from sb3_epr.zoo_scripts import ALGO_NAME, run_zoo_module, script_argv

# command -> what it does (the first line of ``--help``)
COMMANDS: dict[str, str] = {
    "train": "train an agent (rl_zoo3.train)",
    "enjoy": "run a trained agent (rl_zoo3.enjoy)",
    "optimize": "search hyper-parameters with Optuna (rl_zoo3.train --optimize-hyperparameters)",
    "record_video": "record an MP4 of a trained agent (rl_zoo3.record_video)",
    "record_training": "record the checkpoints, best and final model of a run into one MP4 (sb3_epr.videos)",
    "push_to_hub": "build the Hugging Face Hub repository of a trained agent and upload it (sb3_epr.hub)",
    "load_from_hub": "download an agent from the Hugging Face Hub into a log folder (sb3_epr.hub)",
    "plot_train": "plot the training episodes' returns of one or more algorithms (rl_zoo3.plots.plot_train)",
    "all_plots": "plot and tabulate the evaluations of one or more algorithms (rl_zoo3.plots.all_plots)",
}
# the commands that render an env: MUJOCO_GL=egl (headless) unless it is set
RENDERING_COMMANDS = ("record_video", "record_training", "push_to_hub")
CONFIG_SUFFIXES = (".yml", ".yaml")


def _config_dir() -> pathlib.Path:
    """The shipped configs: ``sb3_epr/zoo_configs/`` in a wheel, the checkout's top-level ``zoo_configs/`` otherwise."""
    package = pathlib.Path(__file__).resolve().parent
    shipped = package / "zoo_configs"
    return shipped if shipped.is_dir() else package.parent / "zoo_configs"


CONFIG_DIR = _config_dir()
DEFAULT_CONFIG = CONFIG_DIR / "epr.yml"
PAPER_CONFIG = CONFIG_DIR / "epr_paper.yml"


def resolve_config(name: str) -> str:
    """
    The ``--conf-file`` to hand to rl-zoo3: ``name`` itself if it is a file, else the shipped config it names.

    ``epr_paper``, ``epr_paper.yml``, ``zoo_configs/epr_paper.yml`` and ``benchmark/sac`` all name files of
    :data:`CONFIG_DIR`. A dotted name without a YAML suffix that names no file is passed on unchanged (rl-zoo3 also
    accepts a Python module, e.g. ``hyperparams.python.my_config``).

    :param name: the value given to ``--conf-file``
    :return: the path or name for rl-zoo3
    :raises FileNotFoundError: when ``name`` is a YAML or plain name that is neither a file nor a shipped config
    """
    if pathlib.Path(name).is_file():
        return name
    relative = pathlib.PurePath(name)
    if relative.parts[:1] == ("zoo_configs",):
        relative = pathlib.PurePath(*relative.parts[1:])
    if relative.is_absolute() or not relative.parts:
        return name
    if relative.suffix in CONFIG_SUFFIXES:
        candidates = [relative]
    else:
        candidates = [relative.with_name(relative.name + suffix) for suffix in CONFIG_SUFFIXES]
    for candidate in candidates:
        shipped = CONFIG_DIR / candidate
        if shipped.is_file():
            return str(shipped)
    if relative.suffix in CONFIG_SUFFIXES or "." not in name:
        raise FileNotFoundError(
            f"--conf-file {name}: no such file, and no shipped config of that name (shipped: {', '.join(shipped_configs())})"
        )
    return name


def shipped_configs() -> list[str]:
    """:return: the names of the shipped configs (``epr``, ``epr_paper``, ``benchmark/sac``, ...)"""
    return sorted(str(path.relative_to(CONFIG_DIR).with_suffix("")) for path in CONFIG_DIR.rglob("*.yml"))


class EnjoyEPR(EPR):
    """
    :class:`EPR` as registered for ``enjoy``: rl-zoo3's enjoy script loads a model with ``buffer_size=1`` only for
    the off-policy algorithms it knows by name, so this class loads EPR with ``buffer_size=2`` (its smallest; acting
    needs no replay buffer).
    The loaded model is an ordinary EPR model.
    """

    @classmethod
    def load(cls, path: Any, *args: Any, **kwargs: Any) -> EPR:  # type: ignore[override]
        """Load an EPR model without allocating its replay buffer (see :meth:`EPR.load`)."""
        kwargs.setdefault("buffer_size", 2)
        return EPR.load(path, *args, **kwargs)


def register_epr(enjoy: bool = False) -> None:
    """
    Register EPR in rl-zoo3's registries (idempotent).

    :param enjoy: register :class:`EnjoyEPR` (loads without a replay buffer) instead of :class:`EPR`
    """
    rl_zoo3.ALGOS[ALGO_NAME] = EnjoyEPR if enjoy else EPR
    hyperparams_opt.HYPERPARAMS_SAMPLER[ALGO_NAME] = sample_epr_params
    hyperparams_opt.HYPERPARAMS_CONVERTER[ALGO_NAME] = convert_epr_params


def _zoo_arguments(command: str, arguments: list[str]) -> list[str]:
    """The argument list handed to rl-zoo3 (adds the default config and the optimize flag)."""
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo", default=None)
    parser.add_argument("-conf", "--conf-file", default=None)
    known, _ = parser.parse_known_args(arguments)
    arguments = list(arguments)
    if known.conf_file is not None:
        resolved = resolve_config(known.conf_file)
        for i, argument in enumerate(arguments):
            if argument in ("-conf", "--conf-file") and i + 1 < len(arguments) and arguments[i + 1] == known.conf_file:
                arguments[i + 1] = resolved
            elif argument.startswith("--conf-file=") and argument.split("=", 1)[1] == known.conf_file:
                arguments[i] = f"--conf-file={resolved}"
    if known.algo is None:
        arguments = ["--algo", ALGO_NAME, *arguments]
    if command in ("train", "optimize") and (known.algo in (None, ALGO_NAME)) and known.conf_file is None:
        if not DEFAULT_CONFIG.is_file():
            raise FileNotFoundError(
                f"No --conf-file given and the shipped default config {DEFAULT_CONFIG} does not exist (a broken "
                "install? reinstall sb3_epr): pass --conf-file path/to/epr.yml"
            )
        arguments += ["--conf-file", str(DEFAULT_CONFIG)]
    if command == "optimize" and not {"-optimize", "--optimize-hyperparameters"} & set(arguments):
        arguments.append("--optimize-hyperparameters")
    return arguments


def usage() -> str:
    """:return: the launcher's help text: its commands, one per line"""
    width = max(map(len, COMMANDS))
    lines = [f"  {name:<{width}}  {text}" for name, text in COMMANDS.items()]
    return (
        f"usage: python -m sb3_epr.zoo {{{','.join(COMMANDS)}}} [arguments]\n\n"
        "rl-zoo3's scripts with EPR registered as --algo epr (the default).\n\ncommands:\n"
        + "\n".join(lines)
        + "\n\n`python -m sb3_epr.zoo COMMAND --help` lists the arguments of a command."
    )


def choose_headless_rendering() -> None:
    """On Linux, set ``MUJOCO_GL=egl`` (offscreen, a GPU or Mesa) when it is unset, before an env renders."""
    if sys.platform.startswith("linux"):
        os.environ.setdefault("MUJOCO_GL", "egl")


def _script(command: str) -> Callable[[list[str]], Any]:
    """:return: the function that runs ``command`` on its (already completed) arguments"""
    if command == "enjoy":
        from rl_zoo3.enjoy import enjoy

        return lambda arguments: _call(enjoy, command, arguments)
    if command in ("train", "optimize"):
        from rl_zoo3.train import train

        return lambda arguments: _call(train, command, arguments)
    if command == "record_video":
        return lambda arguments: run_zoo_module("rl_zoo3.record_video", command, arguments)
    if command == "record_training":
        from sb3_epr import videos

        return videos.record_training
    if command in ("push_to_hub", "load_from_hub"):
        from sb3_epr import hub

        return hub.push_to_hub if command == "push_to_hub" else hub.load_from_hub
    from sb3_epr import plots

    return plots.plot_train if command == "plot_train" else plots.all_plots


def _call(script: Callable[[], Any], command: str, arguments: Sequence[str]) -> None:
    """Run an rl-zoo3 script function that reads ``sys.argv`` on ``arguments``."""
    with script_argv(f"sb3_epr.zoo {command}", arguments):
        script()


def main(argv: Sequence[str] | None = None) -> None:
    """
    Run an rl-zoo3 script with EPR registered.

    :param argv: ``[command, *arguments]`` with command one of :data:`COMMANDS` (default: ``sys.argv[1:]``);
        ``--help`` prints the commands
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] in (["-h"], ["--help"]):
        print(usage())
        return
    if not argv or argv[0] not in COMMANDS:
        raise SystemExit(f"{usage()}\n\ngot {argv[:1] or 'no command'}")
    command, arguments = argv[0], argv[1:]
    if command in ("train", "enjoy", "optimize", "record_video", "record_training", "push_to_hub", "load_from_hub"):
        arguments = _zoo_arguments(command, arguments)
    # the scripts that load a trained agent use the loader without a replay buffer
    register_epr(enjoy=command not in ("train", "optimize"))
    if command in RENDERING_COMMANDS:
        choose_headless_rendering()
    _script(command)(arguments)


if __name__ == "__main__":
    main()
