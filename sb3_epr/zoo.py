"""
rl-zoo3 launcher for EPR.

    python -m sb3_epr.zoo train    --algo epr --env Pendulum-v1 [any rl-zoo3 train flag]
    python -m sb3_epr.zoo enjoy    --algo epr --env Pendulum-v1 -f logs [any rl-zoo3 enjoy flag]
    python -m sb3_epr.zoo optimize --algo epr --env Pendulum-v1 --n-trials 20 [--storage URL --study-name NAME]

(also installed as the console script ``sb3-epr-zoo``). Before handing over to ``rl_zoo3.train.train`` or
``rl_zoo3.enjoy.enjoy`` unchanged, it

- imports :mod:`sb3_epr`, which registers the package's env ids (and rl-zoo3's classic ``NoVel`` ids);
- registers :class:`sb3_epr.EPR` as ``rl_zoo3.ALGOS["epr"]``, and its Optuna sampler and converter
  (:mod:`sb3_epr.hyperparams`) as ``rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER["epr"]`` and
  ``HYPERPARAMS_CONVERTER["epr"]``;
- for ``train``/``optimize`` with ``--algo epr`` and no ``--conf-file``, points rl-zoo3 at the shipped
  ``zoo_configs/epr.yml`` (rl-zoo3 ships no ``epr.yml``);
- resolves ``--conf-file NAME`` to a shipped config when ``NAME`` is not a file: ``epr_paper``, ``epr_paper.yml``,
  ``zoo_configs/epr_paper.yml`` and ``benchmark/sac`` all name files of :data:`CONFIG_DIR`, from any directory;
- ``optimize`` is ``train --optimize-hyperparameters``.

Every other algorithm of rl-zoo3 works through the launcher as it does through ``python -m rl_zoo3.train``.
"""

import argparse
import pathlib
import sys
import warnings
from collections.abc import Sequence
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

ALGO_NAME = "epr"
COMMANDS = ("train", "enjoy", "optimize")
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


def main(argv: Sequence[str] | None = None) -> None:
    """
    Run an rl-zoo3 script with EPR registered.

    :param argv: ``[command, *rl-zoo3 arguments]`` with command among ``train``, ``enjoy``, ``optimize``
        (default: ``sys.argv[1:]``)
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        raise SystemExit(
            f"usage: python -m sb3_epr.zoo {{{','.join(COMMANDS)}}} [rl-zoo3 arguments]\n"
            f"got {argv[:1] or 'no command'}; run e.g. `python -m sb3_epr.zoo train --help` for rl-zoo3's flags"
        )
    command, arguments = argv[0], _zoo_arguments(argv[0], argv[1:])
    register_epr(enjoy=command == "enjoy")
    if command == "enjoy":
        from rl_zoo3.enjoy import enjoy as script
    else:
        from rl_zoo3.train import train as script
    saved_argv = sys.argv
    sys.argv = [f"sb3_epr.zoo {command}", *arguments]
    try:
        script()
    finally:
        sys.argv = saved_argv


if __name__ == "__main__":
    main()
