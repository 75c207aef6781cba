from sb3_dasp.common.policies import MlpPolicy
from sb3_dasp.rorl.rorl import RORL

__all__ = ["RORL", "MlpPolicy"]
