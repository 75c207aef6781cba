"""
Build a Minari dataset aside and publish it atomically, one build of an id at a time.

A build of ``<namespace>/<name>-vN`` happens beside its final folder ``$MINARI_DATASETS_PATH/<namespace>/<name>-vN``:

- ``.<name>-vN.lock``: a lock file holding the builder's pid. The lock itself is an ``flock`` that the kernel
  releases when its process dies, however it dies; a second build of the id is refused while the first one lives,
  and takes the lock over (and says so) once it is dead.
- ``.<name>-vN.tmp-<pid>-<token>/data``: the dataset being written (hidden: Minari lists no folder starting with
  a dot). It is published only once complete: its episode and step counts match its metadata and the count the
  builder expected, it loads with Minari, and its files are synced to the disk; then it is renamed into place.
- ``.<name>-vN.old-<pid>-<token>``: an existing dataset that ``force`` replaces is moved aside just before the
  rename, and deleted just after it.

A build killed at any point leaves the previous dataset (or none) and hidden leftovers; the next build in the same
folder removes them, restores a previous dataset that a kill between the two renames left aside, and logs (warning
level) what it did.
"""

from __future__ import annotations

import logging
import os
import re
import secrets
import shutil
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO

import minari
from minari import MinariDataset
from minari.namespace import create_namespace, list_local_namespaces
from minari.storage import get_dataset_path

from sb3_dasp.common.atomic import AtomicWriteError, fsync_folder, process_alive, write_error
from sb3_dasp.common.validation import check_bool
from sb3_dasp.datasets.loading import DatasetIntegrityError, check_dataset_files, check_dataset_id

try:
    import fcntl
except ImportError:  # Windows: the lock falls back to an exclusive file with a pid check
    fcntl = None  # type: ignore[assignment]

logger = logging.getLogger(__name__)

#: Name parts of the hidden folders of a build (after ``.<name>-vN``).
STAGE_MARK, ASIDE_MARK = ".tmp-", ".old-"


class DatasetBusyError(RuntimeError):
    """Another live process is building the same dataset id."""


class DatasetWriteError(AtomicWriteError):
    """Writing a dataset failed (disk full, read-only file system, ...): nothing was published."""


def dataset_path(dataset_id: str) -> Path:
    """
    Folder of a dataset (``$MINARI_DATASETS_PATH/<dataset_id>``), with a clear error if its root cannot be made.

    :param dataset_id: Minari dataset id.
    :return: The folder (it may not exist).
    """
    try:
        return get_dataset_path(dataset_id)  # this creates $MINARI_DATASETS_PATH if needed
    except OSError as error:
        raise _write_error(os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets"), error, dataset_id) from error


def dataset_exists(dataset_id: str) -> bool:
    """
    Whether a dataset is stored at the id's folder (it has a ``data`` folder, as :func:`minari.load_dataset` wants).

    :param dataset_id: Minari dataset id.
    :return: Whether it exists; an empty folder (left by a failed write of older versions) does not count.
    """
    return (dataset_path(dataset_id) / "data").is_dir()


def _write_error(path: str | os.PathLike, error: OSError, dataset_id: str) -> AtomicWriteError:
    """A :class:`DatasetWriteError` naming the path (the error's file where it names one), the cause and the
    dataset."""
    note = "Nothing was published: a previous version of the dataset, if any, is unchanged."
    path = getattr(error, "filename", None) or path
    return write_error(path, error, f"write dataset {dataset_id!r} at", DatasetWriteError, note)


def _as_os_error(error: BaseException) -> OSError | None:
    """
    The OS error behind an exception raised while writing: the exception itself, or the one h5py describes.

    h5py reports a failed write of HDF5 (a full disk, say) as a ``ValueError`` or ``RuntimeError`` whose text
    quotes ``errno = 28`` and the file name; it is rebuilt here as an ``OSError`` with that errno and file.
    """
    if isinstance(error, OSError):
        return error
    code = re.search(r"errno = (\d+),", str(error))
    if not isinstance(error, ValueError | RuntimeError) or code is None:
        return None
    name = re.search(r"filename = '([^']*)'", str(error))
    return OSError(int(code.group(1)), os.strerror(int(code.group(1))), name.group(1) if name else None)


def _read_pid(file: IO[str]) -> int | None:
    """The pid written in a lock file, or None if it holds none (yet)."""
    file.seek(0)
    text = file.read().strip()
    return int(text) if text.isdigit() else None


class DatasetLock:
    """
    Exclusive lock of one dataset id among processes, held while it is built: ``.<name>-vN.lock`` beside it.

    With ``fcntl`` (POSIX) the lock is an ``flock`` on the file, released by the kernel when its holder dies;
    the file holds the holder's pid, for messages. Elsewhere (Windows) only the pid in the file is checked, a
    weaker lock.

    :param dataset_id: Minari dataset id.
    """

    def __init__(self, dataset_id: str):
        self.dataset_id = dataset_id
        target = dataset_path(dataset_id)
        self.path = target.with_name(f".{target.name}.lock")
        self.file: IO[str] | None = None

    def _busy(self, pid: int | None) -> DatasetBusyError:
        holder = f"process {pid}" if pid is not None else "another process"
        return DatasetBusyError(
            f"Dataset {self.dataset_id!r} is being built by {holder} (lock {self.path}): wait for that build to "
            "finish, or build another id."
        )

    def acquire(self) -> DatasetLock:
        """
        Take the lock, or raise at once if a live process holds it.

        :return: The lock.
        :raises DatasetBusyError: Naming the id and the pid of the holder.
        """
        while self.file is None:
            file = open(self.path, "a+", encoding="ascii")  # noqa: SIM115  (kept open while the lock is held)
            if fcntl is not None:
                try:
                    fcntl.flock(file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    holder = _read_pid(file)
                    file.close()
                    raise self._busy(holder) from None
                # A releasing holder unlinks the file before unlocking it: a lock won on an unlinked file is void.
                try:
                    same = os.path.samestat(os.fstat(file.fileno()), os.stat(self.path))
                except FileNotFoundError:
                    same = False
                if not same:
                    file.close()
                    continue
            else:
                holder = _read_pid(file)
                if holder is not None and holder != os.getpid() and process_alive(holder):
                    file.close()
                    raise self._busy(holder)
            previous = _read_pid(file)
            if previous is not None and previous != os.getpid():
                logger.warning(
                    "Took over the lock %s of dataset %r from process %d, which is gone.",
                    self.path,
                    self.dataset_id,
                    previous,
                )
            file.seek(0)
            file.truncate()
            file.write(f"{os.getpid()}\n")
            file.flush()
            self.file = file
        return self

    def release(self) -> None:
        """Remove the lock file and release the lock (in that order, see :meth:`acquire`)."""
        if self.file is None:
            return
        with suppress(OSError):
            self.path.unlink()
        self.file.close()  # closing the file releases the flock
        self.file = None

    def __enter__(self) -> DatasetLock:
        return self.acquire()

    def __exit__(self, *exc_info: object) -> None:
        self.release()


def _leftovers(target: Path, mark: str) -> list[Path]:
    """The hidden folders ``.<name><mark>*`` of a dataset's builds, oldest first."""
    found = [path for path in target.parent.glob(f".{target.name}{mark}*") if path.is_dir()]
    return sorted(found, key=lambda path: path.stat().st_mtime)


def _pid_of(leftover: Path, mark: str) -> str:
    """The pid in the name of a build's hidden folder (``.<name><mark><pid>-<token>``)."""
    return leftover.name.rsplit(mark, 1)[-1].split("-", 1)[0]


def recover(dataset_id: str) -> list[str]:
    """
    Clean up after interrupted builds of a dataset; call it holding the id's :class:`DatasetLock`.

    Removes the temporary folders of dead builds (no live build of the id can have one while the lock is held),
    restores the previous dataset if a build died between moving it aside and renaming the new one in, and removes
    a previous dataset left aside after a completed replacement.

    :param dataset_id: Minari dataset id.
    :return: One line per action taken (each also logged as a warning).
    """
    target = dataset_path(dataset_id)
    actions = []
    for stage in _leftovers(target, STAGE_MARK):
        shutil.rmtree(stage, ignore_errors=True)
        pid = _pid_of(stage, STAGE_MARK)
        actions.append(f"Removed {stage}, left by an interrupted build of {dataset_id!r} (process {pid}).")
    asides = _leftovers(target, ASIDE_MARK)
    if asides and not (target / "data").is_dir():
        with suppress(OSError):  # an empty folder where the dataset should be (older versions left them)
            target.rmdir()
        if target.exists():  # something else is in the way: keep the previous dataset aside, untouched
            actions.append(f"Kept {asides[-1]}, the previous {dataset_id!r}, aside: {target} is in the way.")
            asides = []
        else:
            newest = asides.pop()
            os.rename(newest, target)
            actions.append(
                f"Restored the previous {dataset_id!r} from {newest}: a replacement by process "
                f"{_pid_of(newest, ASIDE_MARK)} was interrupted before the new dataset was renamed in."
            )
    for aside in asides:
        shutil.rmtree(aside, ignore_errors=True)
        pid = _pid_of(aside, ASIDE_MARK)
        actions.append(f"Removed {aside}, the replaced version of {dataset_id!r} (process {pid}).")
    for action in actions:
        logger.warning(action)
    return actions


def recover_siblings(dataset_id: str) -> list[str]:
    """
    Clean up after dead builds of the other datasets in the id's folder: :func:`recover` each id that has hidden
    leftovers there and whose lock is free (a live build's leftovers are its own, and are left alone).

    :param dataset_id: Minari dataset id.
    :return: One line per action taken (each also logged as a warning).
    """
    namespace = check_dataset_id(dataset_id)[0]
    target = dataset_path(dataset_id)
    names = set()
    for path in target.parent.glob(".*"):  # ".<name>.tmp-...", ".<name>.old-..." and ".<name>.lock"
        for mark in (STAGE_MARK, ASIDE_MARK, ".lock"):
            if mark in path.name:
                names.add(path.name[1:].split(mark, 1)[0])
    actions = []
    for name in sorted(names - {target.name}):
        sibling = name if namespace is None else f"{namespace}/{name}"
        try:
            check_dataset_id(sibling)
            with DatasetLock(sibling):
                actions += recover(sibling)
        except (ValueError, DatasetBusyError):  # not a dataset's leftover, or a live build
            continue
    return actions


def _fsync_tree(root: Path) -> None:
    """Flush every file and folder under ``root`` to the disk, so that a power loss cannot leave it partial."""
    for folder, _, files in os.walk(root):
        for name in files:
            descriptor = os.open(os.path.join(folder, name), os.O_RDONLY)
            try:
                os.fsync(descriptor)
            finally:
                os.close(descriptor)
        fsync_folder(folder)


class StagedDataset:
    """
    A dataset being written in a hidden folder beside its final place; see :func:`staged_dataset`.

    :param dataset_id: Minari dataset id.
    :param force: Whether :meth:`publish` may replace an existing dataset.
    """

    def __init__(self, dataset_id: str, force: bool = False):
        self.dataset_id = dataset_id
        self.force = force
        self.target = dataset_path(dataset_id)
        self.root = self.target.with_name(f".{self.target.name}{STAGE_MARK}{os.getpid()}-{secrets.token_hex(4)}")
        #: Folder to give :meth:`minari.dataset.minari_storage.MinariStorage.new` (it creates it).
        self.data_path = self.root / "data"
        self.published = False

    def publish(self, expected_steps: int | None = None) -> MinariDataset:
        """
        Check the written dataset, then rename it into place (replacing the old one only now, with ``force``).

        :param expected_steps: Number of transitions the builder wrote (``None``: not checked).
        :return: The published dataset, as :func:`minari.load_dataset` loads it.
        :raises DatasetIntegrityError: If the written files are incomplete; nothing is published.
        """
        check_dataset_files(self.data_path, self.dataset_id, expected_steps)
        try:
            MinariDataset(self.data_path)  # what minari.load_dataset does, before anyone can load it
        except Exception as error:
            raise DatasetIntegrityError(
                f"The new dataset {self.dataset_id!r} written at {self.data_path} does not load with Minari "
                f"({type(error).__name__}: {error}); nothing was published."
            ) from error
        _fsync_tree(self.root)
        aside = None
        if self.target.exists():
            if (self.target / "data").is_dir() and not self.force:
                raise FileExistsError(
                    f"Dataset {self.dataset_id!r} appeared at {self.target} during the build: pass --force "
                    "(force=True) to replace it, or choose another id."
                )
            aside = self.target.with_name(f".{self.target.name}{ASIDE_MARK}{os.getpid()}-{secrets.token_hex(4)}")
            os.rename(self.target, aside)
        try:
            os.rename(self.root, self.target)  # a kill between the two renames is undone by the next build (recover)
        except BaseException:
            if aside is not None:  # put the previous dataset back at once
                os.rename(aside, self.target)
            raise
        self.published = True
        fsync_folder(self.target.parent)
        if aside is not None:
            shutil.rmtree(aside, ignore_errors=True)
        return minari.load_dataset(self.dataset_id)


def check_new_dataset_id(dataset_id: str, force: bool = False, source_ids: Sequence[str] = ()) -> None:
    """
    Raise a clear error if ``dataset_id`` is malformed (or has no version), is one of its sources, or names an
    existing dataset and ``force`` is false.

    :param dataset_id: Minari dataset id, ``<namespace>/<name>-v<version>``.
    :param force: Allow an existing dataset to be replaced.
    :param source_ids: Ids of the datasets the new one is made from.
    """
    check_dataset_id(dataset_id)
    check_bool("force", force)  # a string such as "no" would replace the dataset
    if dataset_id in source_ids:
        raise ValueError(f"Dataset {dataset_id!r} cannot be written over its own source: choose another id.")
    if dataset_exists(dataset_id) and not force:
        raise FileExistsError(
            f"Dataset {dataset_id!r} already exists at {dataset_path(dataset_id)}: "
            "pass --force (force=True) to replace it, or choose another id."
        )


def _ensure_namespace(dataset_id: str) -> None:
    """Create the id's namespace (and its folder) as :func:`minari.create_dataset_from_buffers` would."""
    namespace = check_dataset_id(dataset_id)[0]
    if namespace is not None and namespace not in list_local_namespaces():
        with suppress(ValueError):  # another build created it meanwhile
            create_namespace(namespace)


@contextmanager
def staged_dataset(dataset_id: str, force: bool = False, source_ids: Sequence[str] = ()) -> Iterator[StagedDataset]:
    """
    Build a dataset aside: lock its id, clean up after dead builds, and give a hidden folder to write it in.

    Write the dataset with Minari's storage at ``stage.data_path``, then call ``stage.publish(expected_steps)``
    inside the ``with`` block. If the block raises (or ends without publishing), the hidden folder is removed and
    nothing changes at the dataset's place. An ``OSError`` (disk full, read-only) is raised as a
    :class:`DatasetWriteError` naming the path and the dataset. ::

        with staged_dataset("local/hopper/medium-v0", force) as stage:
            storage = MinariStorage.new(stage.data_path, env_spec=gym.spec("Hopper-v5"))
            ...
            return stage.publish(expected_steps=n)

    :param dataset_id: Minari dataset id.
    :param force: Replace an existing dataset (at the final rename only).
    :param source_ids: Ids of the datasets the new one is made from (it may not be one of them).
    :return: A context manager yielding the :class:`StagedDataset`.
    :raises DatasetBusyError: If a live process builds the same id.
    :raises FileExistsError: If the dataset exists and ``force`` is false.
    """
    check_new_dataset_id(dataset_id, force, source_ids)
    stage = None
    try:
        _ensure_namespace(dataset_id)
        with DatasetLock(dataset_id):
            recover(dataset_id)
            recover_siblings(dataset_id)
            check_new_dataset_id(dataset_id, force, source_ids)  # again, under the lock
            stage = StagedDataset(dataset_id, force)
            stage.root.mkdir()
            try:
                yield stage
            finally:
                if not stage.published:
                    shutil.rmtree(stage.root, ignore_errors=True)
    except (DatasetWriteError, FileExistsError, FileNotFoundError):
        raise
    except Exception as error:
        os_error = _as_os_error(error)  # a failed write (disk full, read-only), not a bad input
        if os_error is None:
            raise
        path = stage.root if stage is not None else dataset_path(dataset_id)
        raise _write_error(path, os_error, dataset_id) from error
