from sb3_dasp.dasp.authors_model import AuthorsDASPModel
from sb3_dasp.dasp.dasp import DASP
from sb3_dasp.dasp.density import DASPModel
from sb3_dasp.dasp.policies import DASPPolicy, MlpPolicy

__all__ = ["DASP", "AuthorsDASPModel", "DASPModel", "DASPPolicy", "MlpPolicy"]
