from sb3_epr.epr.epr import EPR
from sb3_epr.epr.policies import CnnPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["EPR", "CnnPolicy", "MlpPolicy", "MultiInputPolicy"]
