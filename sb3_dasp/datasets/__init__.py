"""Minari datasets: resolve and check them (``loading``), build them offline (``build``, ``recipes``)."""

from sb3_dasp.datasets.build import (
    D4RL_REF_SCORES,
    collect,
    combine,
    export_policy,
    load_policy,
    mix,
    replay,
    subset,
    train_behavior,
)
from sb3_dasp.datasets.loading import DatasetIntegrityError, DatasetNotFoundError, resolve_dataset
from sb3_dasp.datasets.publish import DatasetBusyError, DatasetWriteError
from sb3_dasp.datasets.recipes import hopper_recipe

__all__ = [
    "D4RL_REF_SCORES",
    "DatasetBusyError",
    "DatasetIntegrityError",
    "DatasetNotFoundError",
    "DatasetWriteError",
    "collect",
    "combine",
    "export_policy",
    "hopper_recipe",
    "load_policy",
    "mix",
    "replay",
    "resolve_dataset",
    "subset",
    "train_behavior",
]
