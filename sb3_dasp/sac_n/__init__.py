from sb3_dasp.common.policies import MlpPolicy
from sb3_dasp.sac_n.sac_n import SACN, LossTerms, TrainBatch

__all__ = ["SACN", "LossTerms", "MlpPolicy", "TrainBatch"]
