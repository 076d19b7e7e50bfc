"""sb3_epr: Energy-based Predictive Representations (EPR) for Stable-Baselines3."""

import os

from sb3_epr.epr import EPR, CnnPolicy, MlpPolicy, MultiInputPolicy
from sb3_epr.wrappers import register_envs

# Read version from file
version_file = os.path.join(os.path.dirname(__file__), "version.txt")
with open(version_file) as file_handler:
    __version__ = file_handler.read().strip()

# Register the package's env ids (<Name>NoVel-v5, DMC-*, *Pixels*) and rl-zoo3's classic NoVel ids
register_envs()

__all__ = ["EPR", "CnnPolicy", "MlpPolicy", "MultiInputPolicy", "__version__", "register_envs"]
