"""sb3_epr: Energy-based Predictive Representations (EPR) for Stable-Baselines3."""

import os

from sb3_epr.epr import EPR, CnnPolicy, MlpPolicy, MultiInputPolicy

# Read version from file
version_file = os.path.join(os.path.dirname(__file__), "version.txt")
with open(version_file) as file_handler:
    __version__ = file_handler.read().strip()

__all__ = ["EPR", "CnnPolicy", "MlpPolicy", "MultiInputPolicy", "__version__"]
