"""Minari datasets: resolve and check them, and build them offline.

The modules, each importing only those before it: ``loading`` (resolve and check stored datasets), ``publish``
(staging and atomic publication), ``references`` (environment ids, D4RL's reference scores), ``behavior``
(behaviour policies: train, export, load), ``writer`` (episodes into a new dataset), ``rollout`` (collect),
``transforms`` (mix, subset, combine, replay) and ``recipes`` (whole families of datasets). The public functions
are re-exported here.
"""

from sb3_dasp.datasets.behavior import export_policy, load_policy, train_behavior
from sb3_dasp.datasets.loading import DatasetIntegrityError, DatasetNotFoundError, resolve_dataset
from sb3_dasp.datasets.publish import DatasetBusyError, DatasetWriteError
from sb3_dasp.datasets.recipes import hopper_recipe
from sb3_dasp.datasets.references import D4RL_REF_SCORES, env_reference_scores
from sb3_dasp.datasets.rollout import collect
from sb3_dasp.datasets.transforms import combine, mix, replay, subset

__all__ = [
    "D4RL_REF_SCORES",
    "DatasetBusyError",
    "DatasetIntegrityError",
    "DatasetNotFoundError",
    "DatasetWriteError",
    "collect",
    "combine",
    "env_reference_scores",
    "export_policy",
    "hopper_recipe",
    "load_policy",
    "mix",
    "replay",
    "resolve_dataset",
    "subset",
    "train_behavior",
]
