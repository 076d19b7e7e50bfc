"""
Optional dependencies of the env families, imported when an env is made (never when ``sb3_epr`` is imported).

Each family is an extra of the package: ``pip install "sb3_epr[fetch]"`` (Gymnasium-Robotics),
``"sb3_epr[metaworld]"`` (Meta-World, which pins its own mujoco), ``"sb3_epr[dmc]"`` (Shimmy and dm_control).
"""

import importlib
import os
from types import ModuleType

# extra of the package that installs each optional module
EXTRAS: dict[str, str] = {
    "gymnasium_robotics": "fetch",
    "metaworld": "metaworld",
    "shimmy": "dmc",
    "dm_control": "dmc",
}
# MuJoCo rendering backend chosen when an env that renders offscreen is made and MUJOCO_GL is not set
DEFAULT_MUJOCO_GL: str = "egl"


def import_extra(module: str, env_id: str) -> ModuleType:
    """
    Import an optional dependency of an env family, or say which extra installs it.

    :param module: Top-level module name, one of :data:`EXTRAS`
    :param env_id: The env being made (for the message)
    :return: The imported module
    :raises ImportError: naming ``pip install "sb3_epr[<extra>]"`` when the module is not installed
    """
    extra = EXTRAS[module]
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as error:
        if error.name is None or error.name.split(".")[0] != module:
            raise  # installed, but one of its own imports is missing: show the original error
        raise ImportError(
            f"{env_id} needs the optional package {module!r}, which is not installed: "
            f'pip install "sb3_epr[{extra}]" (or "sb3_epr[all]")'
        ) from error


def choose_mujoco_gl() -> str:
    """
    Pick MuJoCo's OpenGL backend for an env that renders offscreen, when the env is made: keep ``MUJOCO_GL`` if the
    user set it (``glfw`` for a window, ``osmesa`` for software rendering, ``egl`` for a headless GPU or Mesa),
    otherwise set it to :data:`DEFAULT_MUJOCO_GL` (headless). Importing ``sb3_epr`` never touches it.

    :return: The backend in use
    """
    return os.environ.setdefault("MUJOCO_GL", DEFAULT_MUJOCO_GL)
