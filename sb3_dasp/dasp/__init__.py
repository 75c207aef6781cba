from sb3_dasp.dasp.dasp import DASP
from sb3_dasp.dasp.density import AuthorsDASPModel, DASPModel
from sb3_dasp.dasp.policies import DASPPolicy, MlpPolicy

__all__ = ["DASP", "AuthorsDASPModel", "DASPModel", "DASPPolicy", "MlpPolicy"]
