from sb3_dasp.common.policies import MlpPolicy
from sb3_dasp.edac.edac import EDAC

__all__ = ["EDAC", "MlpPolicy"]
