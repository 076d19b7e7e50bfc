"""Build hook: ship the top-level ``zoo_configs/`` inside the wheel as ``sb3_epr/zoo_configs/`` (package data).

Everything else is declared in ``setup.cfg``.
"""

import pathlib
import shutil

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = pathlib.Path(__file__).resolve().parent
ZOO_CONFIGS = "zoo_configs"


class BuildPyWithZooConfigs(build_py):
    """``build_py`` that also copies ``zoo_configs/**/*.yml`` into the built package."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return  # an editable install reads zoo_configs/ from the checkout
        source = ROOT / ZOO_CONFIGS
        if not source.is_dir():
            raise FileNotFoundError(f"{source} is missing: the wheel must ship the rl-zoo3 configs")
        target = pathlib.Path(self.build_lib) / "sb3_epr" / ZOO_CONFIGS
        for config in sorted(source.rglob("*.yml")):
            destination = target / config.relative_to(source)
            destination.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(config, destination)


setup(cmdclass={"build_py": BuildPyWithZooConfigs})
