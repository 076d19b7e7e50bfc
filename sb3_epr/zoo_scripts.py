"""
What the launcher (:mod:`sb3_epr.zoo`) and its own commands (:mod:`sb3_epr.videos`, :mod:`sb3_epr.hub`,
:mod:`sb3_epr.plots`) share: EPR's name in rl-zoo3, and running an rl-zoo3 script on given arguments.
"""

import contextlib
import runpy
import sys
from collections.abc import Iterator, Sequence

ALGO_NAME = "epr"  # EPR's key in rl_zoo3.ALGOS and its log folders


@contextlib.contextmanager
def script_argv(program: str, arguments: Sequence[str]) -> Iterator[None]:
    """
    Let a script's ``argparse`` read ``arguments``: ``sys.argv`` is ``[program, *arguments]`` inside, restored after.

    :param program: the program name shown in the script's messages
    :param arguments: the script's arguments
    """
    saved = sys.argv
    sys.argv = [program, *arguments]
    try:
        yield
    finally:
        sys.argv = saved


def run_zoo_module(module: str, command: str, arguments: Sequence[str]) -> None:
    """
    Run an rl-zoo3 script whose code sits under ``if __name__ == "__main__"`` (``rl_zoo3.record_video``), as
    ``python -m module arguments`` would, in this process (where EPR is registered).

    :param module: the script's module
    :param command: the launcher's command (its name in ``--help`` messages)
    :param arguments: the script's arguments
    """
    with script_argv(f"sb3_epr.zoo {command}", arguments):
        runpy.run_module(module, run_name="__main__", alter_sys=False)
