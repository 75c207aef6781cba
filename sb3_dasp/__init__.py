from sb3_dasp.common.offline_sac import OfflineSAC
from sb3_dasp.dasp import DASP, DASPModel, DASPPolicy
from sb3_dasp.edac import EDAC
from sb3_dasp.rorl import RORL
from sb3_dasp.sac_n import SACN
from sb3_dasp.version import __version__

#: The package's algorithms by the name the zoo (``--algo``), the benchmarks and the docs use: the one registry.
ALGORITHMS: dict[str, type[OfflineSAC]] = {"sacn": SACN, "edac": EDAC, "rorl": RORL, "dasp": DASP}

__all__ = ["ALGORITHMS", "DASP", "EDAC", "RORL", "SACN", "DASPModel", "DASPPolicy", "__version__"]
