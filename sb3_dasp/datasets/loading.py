"""Resolve a Minari dataset from an id or an object, and check that it is intact and usable for offline training."""

from __future__ import annotations

import os
import pathlib
import socket
import warnings
from urllib.parse import urlparse

import gymnasium as gym
import h5py
import minari
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import parse_env_id
from minari import MinariDataset
from minari.dataset.minari_dataset import parse_dataset_id
from minari.dataset.minari_storage import METADATA_FILE_NAME, MinariStorage
from minari.storage import get_dataset_path
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first

from sb3_dasp.common.validation import check_bool

#: Seconds to wait for the Minari remote before giving up on a download.
REMOTE_TIMEOUT = 3.0

_REMOTE_HOSTS = {"hf": "huggingface.co", "gcp": "storage.googleapis.com"}


#: The file in which Minari's HDF5 format stores every episode, as groups ``episode_<i>`` with one dataset per field.
HDF5_FILE = "main_data.hdf5"

#: The form of the dataset ids the builders accept (Minari's, with a version).
DATASET_ID_FORM = "namespace/name-v0"

#: Provenance procedures whose ``size`` is the number of transitions the dataset was built with.
_SIZED_PROCEDURES = ("collect", "mix", "subset")


class DatasetNotFoundError(FileNotFoundError):
    """A dataset id is neither stored locally nor downloadable."""


class DatasetIntegrityError(ValueError):
    """A stored dataset is incomplete or damaged: its files disagree with its metadata, or cannot be read."""


def check_dataset_id(dataset_id: str) -> tuple[str | None, str, int]:
    """Parse a dataset id that must carry a version, ``<namespace>/<name>-v<version>`` (the namespace is optional).

    Minari's own parser accepts an id without version and then fails with a bare ``TypeError``; this one says
    what is wrong and how the id should look.

    :param dataset_id: the id, e.g. ``"local/hopper/medium-v0"``
    :return: namespace (``None`` without one), name and version
    :raises ValueError: naming the id and the expected form
    """
    if not isinstance(dataset_id, str):
        raise TypeError(f"A dataset id must be a str such as 'local/hopper/medium-v0', got {type(dataset_id).__name__}")
    try:
        return parse_dataset_id(dataset_id)
    except TypeError:  # the id matched Minari's pattern without its optional version: int(None)
        raise ValueError(
            f"Dataset id {dataset_id!r} has no version: use the form {DATASET_ID_FORM!r}, e.g. {dataset_id + '-v0'!r}."
        ) from None
    except ValueError:
        raise ValueError(
            f"Dataset id {dataset_id!r} is malformed: use the form {DATASET_ID_FORM!r} (letters, digits, '-' and '_', "
            "namespace parts separated by '/'), e.g. 'local/hopper/medium-v0'."
        ) from None


def _rebuild_hint(dataset_id: str) -> str:
    """What to do about a damaged dataset."""
    return (
        "An interrupted or failed write leaves a dataset like this: rebuild it "
        f"(`python -m sb3_dasp.datasets <command> ... --dataset-id {dataset_id} --force`) "
        f"or download it again (`minari download {dataset_id}`)."
    )


def _episode_steps(file: h5py.File, episode: str) -> int:
    """Number of transitions of one episode group: the length of its rewards (h5py's low-level API: no read)."""
    return int(h5py.h5d.open(file.id, f"{episode}/rewards".encode()).shape[0])


def check_dataset_files(
    data_path: str | os.PathLike, dataset_id: str, expected_steps: int | None = None, deep: bool = True
) -> dict:
    """Check that the files of a dataset in Minari's format are complete and agree with its metadata.

    The metadata must name ``dataset_id``; for the HDF5 format, the file must open and hold exactly the groups
    ``episode_0`` ... ``episode_<total_episodes - 1>``, whose rewards add up to ``total_steps`` (``deep`` only:
    that opens every group, a cost per episode, where the group names come from one listing of the file).
    A dataset built by this package (``provenance`` procedure collect, mix or subset) must also hold the ``size``
    it was built for, which catches a dataset cut short whose metadata agrees with its files. Other formats
    (arrow) are checked on their metadata only.

    :param data_path: the dataset's ``data`` folder (``<MINARI_DATASETS_PATH>/<dataset_id>/data``)
    :param dataset_id: the id the dataset should have
    :param expected_steps: number of transitions it must hold (``None``: whatever its metadata says)
    :param deep: also add up the transitions of every episode group
    :return: the dataset's raw metadata
    :raises DatasetIntegrityError: naming the dataset and the file, on a mismatch or any error reading them
    """
    data_path = pathlib.Path(data_path)
    metadata_file = data_path / METADATA_FILE_NAME
    try:
        metadata = MinariStorage.read_raw_metadata(data_path)
    except (OSError, ValueError) as error:  # missing, unreadable or truncated JSON
        raise DatasetIntegrityError(
            f"Dataset {dataset_id!r}: cannot read {metadata_file} ({type(error).__name__}: {error}). "
            f"{_rebuild_hint(dataset_id)}"
        ) from error
    n_episodes, n_steps = metadata.get("total_episodes"), metadata.get("total_steps")
    problem = None
    if metadata.get("dataset_id") != dataset_id:
        problem = f"{metadata_file} names dataset {metadata.get('dataset_id')!r}"
    elif not isinstance(n_episodes, int) or not isinstance(n_steps, int):
        problem = f"{metadata_file} has no integer total_episodes and total_steps"
    elif expected_steps is not None and n_steps != expected_steps:
        problem = f"{metadata_file} counts {n_steps} transitions where {expected_steps} were written"
    else:
        provenance = metadata.get("provenance")
        if isinstance(provenance, dict) and provenance.get("procedure") in _SIZED_PROCEDURES:
            size = provenance.get("size")
            if isinstance(size, int) and size != n_steps:
                problem = f"it holds {n_steps} transitions but was built for {size} (provenance size): it is partial"
    if problem is None and metadata.get("data_format", "hdf5") == "hdf5":
        problem = _check_hdf5(data_path / HDF5_FILE, dataset_id, n_episodes, n_steps, deep)
    if problem is not None:
        raise DatasetIntegrityError(
            f"Dataset {dataset_id!r} is incomplete or damaged: {problem}. {_rebuild_hint(dataset_id)}"
        )
    return metadata


def _check_hdf5(path: pathlib.Path, dataset_id: str, n_episodes: int, n_steps: int, deep: bool) -> str | None:
    """Compare Minari's HDF5 file with the metadata's counts; return the problem found, or None."""
    try:
        with h5py.File(path, "r") as file:
            names = set(file.keys())
            wanted = [f"episode_{i}" for i in range(n_episodes)]
            missing = [name for name in wanted if name not in names]
            if missing:
                shown = ", ".join(missing[:3]) + (", ..." if len(missing) > 3 else "")
                return f"{path} lacks {len(missing)} of its {n_episodes} episode groups ({shown})"
            if len(names) != n_episodes:
                return f"{path} holds {len(names)} groups where its metadata counts {n_episodes} episodes"
            if not deep:
                return None
            steps = sum(_episode_steps(file, name) for name in wanted)
    except (OSError, KeyError, RuntimeError, ValueError) as error:  # what h5py raises on a damaged file
        raise DatasetIntegrityError(
            f"Dataset {dataset_id!r}: cannot read {path} ({type(error).__name__}: {error}). {_rebuild_hint(dataset_id)}"
        ) from error
    if steps != n_steps:
        return f"the episodes of {path} hold {steps} transitions where its metadata counts {n_steps}"
    return None


def check_dataset(dataset: MinariDataset) -> MinariDataset:
    """Check a loaded dataset's files against its metadata (see :func:`check_dataset_files`), without adding up the
    transitions of every episode group: the offline buffer does that as it loads them.

    :param dataset: the dataset
    :return: the same dataset
    :raises DatasetIntegrityError: naming the dataset and the file
    """
    check_dataset_files(dataset.storage.data_path, dataset.id, deep=False)
    return dataset


def _remote_reachable(timeout: float = REMOTE_TIMEOUT) -> tuple[bool, str]:
    """Check within ``timeout`` seconds whether Minari's remote can be reached.

    Minari (through its hub client) retries an unreachable remote for about 25 s; this probe answers in
    ``timeout`` seconds so that a machine without network fails fast.

    :param timeout: seconds allowed for name resolution and the TCP connection
    :return: whether the remote answered, and the host that was tried
    """
    remote = os.environ.get("MINARI_REMOTE", "hf://farama-minari")
    kind = remote.split("://", maxsplit=1)[0]
    host = _REMOTE_HOSTS.get(kind, "")
    if kind == "hf":
        host = urlparse(os.environ.get("HF_ENDPOINT", "https://huggingface.co")).hostname or host
    if not host:
        return True, remote  # an unknown remote kind: let Minari try it
    previous = socket.getdefaulttimeout()
    socket.setdefaulttimeout(timeout)
    try:
        socket.create_connection((host, 443), timeout=timeout).close()
        return True, host
    except OSError:
        return False, host
    finally:
        socket.setdefaulttimeout(previous)


def resolve_dataset(dataset: str | MinariDataset, download: bool = True) -> MinariDataset:
    """Return a Minari dataset from an id or a dataset object.

    A local dataset (under ``$MINARI_DATASETS_PATH``) is loaded directly and its files are checked against its
    metadata (:func:`check_dataset`: counts and group names, not the episodes' arrays). Otherwise, with
    ``download=True``, the dataset is downloaded from Minari's remote, after a quick check that the remote can be
    reached.

    :param dataset: a Minari dataset id (``"mujoco/hopper/medium-v0"``) or a ``MinariDataset``
    :param download: whether to download a dataset that is not stored locally
    :return: the dataset
    :raises DatasetNotFoundError: when the id is neither local nor downloadable
    :raises DatasetIntegrityError: when the local dataset is incomplete or damaged (see :func:`check_dataset_files`)
    """
    check_bool("download", download)
    if isinstance(dataset, MinariDataset):
        return check_dataset(dataset)
    if not isinstance(dataset, str):
        raise TypeError(f"dataset must be a Minari dataset id (str) or a MinariDataset, got {type(dataset).__name__}")
    data_path = get_dataset_path(dataset) / "data"
    if data_path.exists():
        try:
            loaded = minari.load_dataset(dataset)
        except Exception as error:  # truncated metadata, a missing file, an unsupported Minari version...
            raise DatasetIntegrityError(
                f"Dataset {dataset!r} at {data_path} cannot be loaded ({type(error).__name__}: {error}). "
                f"{_rebuild_hint(dataset)}"
            ) from error
        return check_dataset(loaded)
    root = os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")
    suggested, hints = dataset, ""
    try:
        check_dataset_id(dataset)
    except ValueError as error:
        hints += f" {error}"
        suggested = f"{dataset}-v0" if "has no version" in str(error) else dataset
    target = data_path.parent
    aside = sorted(target.parent.glob(f".{target.name}.old-*")) if target.parent.is_dir() else []
    if aside:  # see sb3_dasp.datasets.publish: a build died between its two renames
        hints += (
            f" A replacement of it was interrupted: its previous version waits at {aside[-1]}, and the next build "
            f"of {dataset} (any `python -m sb3_dasp.datasets` command writing it) restores it first."
        )
    how = (
        "Create it locally, e.g. "
        f"`python -m sb3_dasp.datasets collect ENV_ID --policy POLICY --dataset-id {suggested}`, "
        f"or download it on a machine with network with `minari download {suggested}`; "
        f"local datasets are looked up under MINARI_DATASETS_PATH ({root}).{hints}"
    )
    if not download:
        raise DatasetNotFoundError(f"Dataset {dataset!r} is not stored locally. {how}")
    reachable, host = _remote_reachable()
    if not reachable:
        raise DatasetNotFoundError(
            f"Dataset {dataset!r} is not stored locally and Minari's remote ({host}) cannot be reached. {how}"
        )
    try:
        downloaded = minari.load_dataset(dataset, download=True)
    except Exception as error:  # the remote answered but does not have it, or the transfer failed
        raise DatasetNotFoundError(f"Dataset {dataset!r} could not be downloaded ({error}). {how}") from error
    return check_dataset(downloaded)


def check_spaces(dataset: MinariDataset) -> None:
    """Check that a dataset has spaces an MLP policy with continuous actions can learn from.

    :param dataset: the dataset
    :raises ValueError: for non-Box, not one-dimensional, unbounded or empty-range action spaces, Dict/Tuple
        observation spaces, or channel-last images
    """
    if not isinstance(dataset.action_space, spaces.Box):
        raise ValueError(
            f"Dataset {dataset.id!r} has action space {dataset.action_space}; the package's algorithms need a "
            "continuous Box action space (for discrete actions use an offline method for discrete control)."
        )
    if len(dataset.action_space.shape) != 1:  # the actor, the buffer's scaling and the exports act on flat vectors
        raise ValueError(
            f"Dataset {dataset.id!r} has actions of shape {dataset.action_space.shape} ({dataset.action_space}); the "
            "policies act on a flat action vector: collect it with a Box action space of shape (n,)."
        )
    if not (np.isfinite(dataset.action_space.low).all() and np.isfinite(dataset.action_space.high).all()):
        raise ValueError(
            f"Dataset {dataset.id!r} has unbounded actions ({dataset.action_space}); the tanh actor acts within "
            "finite bounds: give the env's action space the finite range its actions take before collecting."
        )
    empty = np.flatnonzero(dataset.action_space.high <= dataset.action_space.low)
    if empty.size:
        raise ValueError(
            f"Dataset {dataset.id!r} has action dimensions {empty.tolist()} with high <= low ({dataset.action_space}): "
            "the actions are scaled to [-1, 1] by the range, so each dimension needs low < high."
        )
    if not isinstance(dataset.observation_space, spaces.Box):
        raise ValueError(
            f"Dataset {dataset.id!r} has observation space {dataset.observation_space}; the MlpPolicy needs a Box "
            "observation space (flatten Dict observations, e.g. with FlattenObservation, before collecting)."
        )
    if is_image_space(dataset.observation_space) and not is_image_space_channels_first(dataset.observation_space):
        raise ValueError(
            f"Dataset {dataset.id!r} has channel-last images ({dataset.observation_space}); SB3 gives the networks "
            "an env's images channel-first (VecTransposeImage), which the dataset's would not match: collect the "
            "images channel-first (transpose them to (channels, height, width) in a wrapper before collecting)."
        )


def check_env_matches(dataset: MinariDataset, observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Check that a dataset's spaces are those of an environment (or of a saved model).

    :param dataset: the dataset
    :param observation_space: the environment's observation space
    :param action_space: the environment's action space
    :raises ValueError: naming both spaces when they differ
    """
    for name, ours, theirs in (
        ("observation", observation_space, dataset.observation_space),
        ("action", action_space, dataset.action_space),
    ):
        same = type(ours) is type(theirs) and ours.shape == theirs.shape
        if same and isinstance(ours, spaces.Box):
            same = np.array_equal(ours.low, theirs.low) and np.array_equal(ours.high, theirs.high)
        if not same:
            raise ValueError(
                f"The env's {name} space {ours} does not match the {name} space {theirs} of dataset {dataset.id!r}: "
                "pass the environment the dataset was collected in (or env=None to recover it from the dataset)."
            )


def check_env_id_matches(dataset: MinariDataset, env_id: str | None) -> None:
    """Check that an environment is the one a dataset was collected in, by id: two environments can share spaces
    (Walker2d and HalfCheetah), and a policy trained on one robot's data would be evaluated on another. Another
    version of the same environment (Hopper-v4 for Hopper-v5 data) is only warned about.

    :param dataset: the dataset
    :param env_id: the environment's id (None, or a dataset without an environment spec: nothing to compare)
    :raises ValueError: naming both ids when the environments differ
    """
    check_env_ids(env_id, dataset_env_id(dataset), dataset.id)


def dataset_env_id(dataset: MinariDataset) -> str | None:
    """The id of the environment a dataset was collected in (None when it stores no environment spec).

    :param dataset: the dataset
    """
    return None if dataset.env_spec is None else dataset.env_spec.id


def check_env_ids(env_id: str | None, data_env_id: str | None, dataset_id: str | None) -> None:
    """:func:`check_env_id_matches` by ids, for a model that has only its dataset's ids (a loaded one).

    :param env_id: the environment's id (None: nothing to compare)
    :param data_env_id: the id of the environment the dataset was collected in (None: nothing to compare)
    :param dataset_id: the dataset's id, for the message
    :raises ValueError: naming both ids when the environments differ
    """
    if env_id is None or data_env_id is None or data_env_id == env_id:
        return
    ours, theirs = parse_env_id(env_id), parse_env_id(data_env_id)
    if ours[:2] != theirs[:2]:
        raise ValueError(
            f"The env {env_id!r} is not the environment {data_env_id!r} dataset {dataset_id!r} was collected in: "
            f"pass env={data_env_id!r} (or env=None to recover it from the dataset), or a dataset of {env_id!r}."
        )
    warnings.warn(
        f"The env {env_id!r} is another version of {data_env_id!r}, the environment dataset {dataset_id!r} was "
        "collected in: its dynamics or rewards may differ",
        stacklevel=4,
    )


def recover_env(dataset: MinariDataset) -> gym.Env | None:
    """Recover the dataset's environment, or None when the dataset stores no environment spec.

    :param dataset: the dataset
    :return: the environment, or None
    """
    if dataset.env_spec is None:
        return None
    return dataset.recover_environment()
