"""
Atomic file writes: a reader finds either the previous file or the complete new one, never a partial one.

The new content is written to a hidden temporary file in the target's folder (same file system, so the final
rename is atomic), flushed and fsynced, then renamed over the target with :func:`os.replace`. If anything fails
or interrupts the write (an exception, ``KeyboardInterrupt``), the temporary file is removed and the target is
left as it was. A process killed outright (``SIGKILL``, power loss) leaves only a hidden ``.<name>.<pid>.<token>.tmp``
file, which the next write of the same target removes once its process is gone.

Typical uses::

    with atomic_write("results.json", "w") as file:
        json.dump(results, file)

    atomic_save("models/last_model", model.save, default_suffix="zip")  # an SB3 model, as models/last_model.zip
"""

from __future__ import annotations

import errno
import io
import logging
import os
import secrets
import stat
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, Any

logger = logging.getLogger(__name__)

#: What the caller of :func:`atomic_write` or :func:`atomic_save` may pass as a path.
PathLike = str | os.PathLike

#: A plain-language reading of the errors a full or protected disk gives, with what to do about each.
_OS_ERROR_HINTS = {
    errno.ENOSPC: "the disk is full: free some space or write elsewhere",
    errno.EDQUOT: "the disk quota is exceeded: free some space or write elsewhere",
    errno.EFBIG: "the file is larger than this system allows (see `ulimit -f`)",
    errno.EROFS: "the file system is read-only: write to another folder",
    errno.EACCES: "permission denied: check the folder's permissions or write elsewhere",
    errno.EPERM: "operation not permitted: check the folder's permissions or write elsewhere",
}


class AtomicWriteError(OSError):
    """
    Writing a file failed (disk full, read-only file system, no permission, ...); the target is unchanged.

    ``errno``, ``strerror`` and ``filename`` are those of the underlying error, with ``filename`` the target's
    path; ``str(error)`` is a one-line message naming the path and what to do.
    """

    def __str__(self) -> str:
        # OSError would print "[Errno N] strerror: filename"; the message given at creation says more.
        return str(self.args[0]) if self.args else super().__str__()


def os_error_hint(error: OSError) -> str:
    """
    Describe an OS error in plain words, with what to do when the cause is a full or protected disk.

    :param error: The error.
    :return: E.g. ``"the disk is full: free some space or write elsewhere"``, else the error's own text.
    """
    if error.errno in _OS_ERROR_HINTS:
        return _OS_ERROR_HINTS[error.errno]
    # Libraries such as h5py raise an OSError without errno whose text says "errno = 28" or similar.
    text = str(error)
    for code, hint in _OS_ERROR_HINTS.items():
        if f"errno = {code}," in text or os.strerror(code) in text:
            return hint
    return error.strerror or text or type(error).__name__


def write_error(
    path: PathLike,
    error: OSError,
    what: str = "write",
    error_class: type[AtomicWriteError] = AtomicWriteError,
    note: str = "",
) -> AtomicWriteError:
    """
    Build an :class:`AtomicWriteError` for a failed write of ``path`` that says what happened and what to do.

    :param path: The file (or folder) that could not be written.
    :param error: The OS error raised by the write.
    :param what: The verb of the message (``"write"``, ``"create"``, ...), with what it acts on besides ``path``.
    :param error_class: The class of the error, :class:`AtomicWriteError` or a subclass.
    :param note: A sentence added to the message (what was left as it was).
    :return: The error, to raise ``from error``.
    """
    message = f"Could not {what} {path}: {os_error_hint(error)} ({type(error).__name__}: {error})."
    wrapped = error_class(f"{message} {note}" if note else message)
    wrapped.errno, wrapped.strerror, wrapped.filename = error.errno, error.strerror, str(path)
    return wrapped


def process_alive(pid: int) -> bool:
    """
    Whether a process with this id runs on this machine (conservatively ``True`` where it cannot be told).

    :param pid: Process id.
    :return: ``False`` only when the process is known to be gone.
    """
    if pid <= 0:
        return False
    if os.name != "posix":  # os.kill(pid, 0) would terminate the process on Windows
        return True
    try:
        os.kill(pid, 0)  # signal 0 checks existence and permission, and sends nothing
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by another user
        return True
    return True


def with_default_suffix(path: PathLike, suffix: str | None) -> Path:
    """
    Append ``.<suffix>`` to a path without suffix, as SB3's ``save`` does with ``"zip"``.

    :param path: The path.
    :param suffix: Suffix without its dot (``"zip"``); ``None`` or ``""`` leaves the path as given.
    :return: ``path`` unchanged if it has a suffix or none is asked, else ``path.<suffix>``.
    """
    path = Path(path)
    if suffix and path.suffix == "":
        return path.with_name(f"{path.name}.{suffix}")
    return path


def _remove_stale_temporaries(target: Path) -> None:
    """Remove the temporary files that killed writers of ``target`` left (their pid is in the name)."""
    with suppress(OSError):  # best effort: a folder that cannot be listed fails the write itself just after
        for leftover in target.parent.glob(f".{target.name}.*.tmp"):
            pid = leftover.name[len(target.name) + 2 :].split(".", 1)[0]
            if pid.isdigit() and not process_alive(int(pid)):
                leftover.unlink(missing_ok=True)
                logger.warning("Removed %s, left by an interrupted write of %s (process %s).", leftover, target, pid)


def fsync_folder(folder: str | os.PathLike[str]) -> None:
    """Make a rename in ``folder`` durable (POSIX; a no-op where folders cannot be opened).

    :param folder: The folder whose entries to flush to the disk.
    """
    with suppress(OSError):
        descriptor = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(descriptor)
        finally:
            os.close(descriptor)


def _add_note(error: BaseException, note: str) -> None:
    """Attach a note to an exception (Python 3.11+; older versions keep the exception as it is)."""
    if hasattr(error, "add_note"):
        error.add_note(note)


@contextmanager
def atomic_write(path: PathLike, mode: str = "wb", *, encoding: str | None = None) -> Iterator[IO[Any]]:
    """
    Open a file for writing that replaces ``path`` atomically when the ``with`` block ends without error.

    The file yielded is a real file of the target's folder, named ``.<name>.<pid>.<token>.tmp``: in ``"wb"`` mode
    an ``io.BufferedWriter``, accepted by SB3's ``save`` and ``save_to_zip_file``, ``torch.save``, ``np.savez``
    and ``pickle.dump``. The target's folder is created if needed (as SB3's save does); an existing target keeps its
    permission bits, a new one gets the usual ``0o666 & ~umask``.

    On any exception in the block or in the final flush, fsync or rename (``KeyboardInterrupt`` included), the
    temporary file is removed, the target is left as it was, and the exception is re-raised: an ``OSError`` as an
    :class:`AtomicWriteError` naming ``path`` (e.g. "the disk is full"), any other one as it is, with a note
    naming ``path`` (Python 3.11+).

    :param path: The file to write.
    :param mode: ``"wb"`` (binary) or ``"w"`` (text).
    :param encoding: Encoding of text mode (default ``"utf-8"``); must be ``None`` in binary mode.
    :return: A context manager yielding the open temporary file.
    :raises AtomicWriteError: When the file cannot be written (the target is unchanged).
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_write mode must be 'wb' or 'w', got {mode!r}: other modes cannot be atomic.")
    if mode == "wb" and encoding is not None:
        raise ValueError("atomic_write takes no encoding in binary mode 'wb'.")
    target = Path(path)
    _remove_stale_temporaries(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        temporary = target.with_name(f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
        # "x": create exclusively, so two writers can never share a temporary file.
        file = open(temporary, mode.replace("w", "x"), encoding=None if mode == "wb" else encoding or "utf-8")  # noqa: SIM115
    except OSError as error:
        raise write_error(target, error) from error
    try:
        with file:
            yield file
            file.flush()
            os.fsync(file.fileno())  # the file, then its folder, reach the disk: no partial target on a power loss
        with suppress(FileNotFoundError):  # an existing target keeps its permissions
            os.chmod(temporary, stat.S_IMODE(os.stat(target).st_mode))
        os.replace(temporary, target)
    except BaseException as error:  # KeyboardInterrupt and GeneratorExit too: never leave a partial target
        with suppress(OSError):
            temporary.unlink()
        if isinstance(error, OSError) and not isinstance(error, AtomicWriteError):
            raise write_error(target, error) from error
        _add_note(error, f"{target} was not written: its previous version, if any, is unchanged.")
        raise
    fsync_folder(target.parent)


def atomic_save(
    path: PathLike | io.IOBase,
    writer: Callable[[io.BufferedWriter], Any],
    *,
    default_suffix: str | None = None,
) -> Path | None:
    """
    Save a file atomically with a function that writes to a binary file object, e.g. SB3's ``model.save``.

    ``writer`` is called with the open temporary file (an ``io.BufferedWriter``, see :func:`atomic_write`); when it
    returns, the file replaces ``path``. For SB3, whose ``save(path)`` appends ``.zip`` to a path without suffix
    but writes a file object as it is, pass ``default_suffix="zip"`` so that the same file is written::

        atomic_save(path, model.save, default_suffix="zip")
        atomic_save(path, lambda file: model.save(file, exclude=["env"]), default_suffix="zip")
        atomic_save(path, lambda file: np.savez(file, **arrays), default_suffix="npz")

    :param path: The file to write. An open file object (as SB3's ``save`` also accepts) is passed to ``writer``
        directly: the caller owns it, and nothing is made atomic.
    :param writer: Function writing the whole content to the file object it is given (it must not close it).
    :param default_suffix: Suffix (without dot) appended to a ``path`` that has none, as SB3 does with ``"zip"``.
    :return: The path written (with the suffix added), or ``None`` when ``path`` was a file object.
    :raises AtomicWriteError: When the file cannot be written (the previous file is unchanged).
    """
    if isinstance(path, io.IOBase):
        writer(path)  # type: ignore[arg-type]  # the caller's binary file object, as SB3's save takes it
        return None
    target = with_default_suffix(path, default_suffix)
    with atomic_write(target, "wb") as file:
        writer(file)  # type: ignore[arg-type]  # typed IO[Any], an io.BufferedWriter in "wb" mode
    return target


def atomic_append(path: PathLike, text: str) -> None:
    """
    Add ``text`` at the end of a text file atomically: the file is rewritten aside with the text added and renamed
    over ``path``, so a reader (or a kill) finds either the previous lines or all of them, never a partial line.
    Meant for the small logs of results the benchmarks keep (JSON lines).

    :param path: The file (created if missing).
    :param text: What to add, usually whole lines ending with a newline.
    :raises AtomicWriteError: When the file cannot be written (the previous file is unchanged).
    """
    target = Path(path)
    try:
        previous = target.read_text(encoding="utf-8") if target.exists() else ""
    except OSError as error:
        raise write_error(target, error, "read") from error
    with atomic_write(target, "w") as file:
        file.write(previous + text)
