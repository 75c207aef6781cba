from sb3_dasp.dasp import DASP, DASPModel, DASPPolicy
from sb3_dasp.edac import EDAC
from sb3_dasp.rorl import RORL
from sb3_dasp.sac_n import SACN
from sb3_dasp.version import __version__

__all__ = ["DASP", "EDAC", "RORL", "SACN", "DASPModel", "DASPPolicy", "__version__"]
