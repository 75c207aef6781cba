"""Saved model zips: the file SB3's ``load`` reads for a path, and the ``data`` JSON read without loading the model."""

from __future__ import annotations

import io
import json
import os
import pathlib
import zipfile
from typing import Any


def saved_zip_path(path: str | os.PathLike[str]) -> pathlib.Path:
    """The file SB3's ``load`` reads for ``path``: the path itself when it exists, else the path with ``.zip``
    appended (``model`` -> ``model.zip``, ``model.v2`` -> ``model.v2.zip``); a path with a suffix that exists in
    neither form is returned as given, for the error message.

    :param path: the path a user gave
    :return: the file
    """
    file = pathlib.Path(path)
    if file.exists():
        return file
    zipped = pathlib.Path(f"{file}.zip")
    return zipped if zipped.exists() or not file.suffix else file


def read_saved_data(path: str | os.PathLike[str] | io.IOBase) -> dict[str, Any]:
    """The ``data`` JSON of a model zip that SB3's ``model.save`` wrote, read without loading the model: it names
    the policy class and, for this package's models, the ``algorithm`` that saved it.

    :param path: the zip (``.zip`` is added to a path without suffix that does not exist), or a seekable file
        object, left at the position it had
    :return: the decoded ``data`` entry
    :raises FileNotFoundError: when there is no such file
    :raises ValueError: naming the file, when it is not a zip with a readable ``data`` entry and a ``policy.pth``
    """
    if isinstance(path, io.IOBase):
        file: pathlib.Path | io.IOBase = path
        start = path.tell()
    else:
        file = saved_zip_path(path)
        if not file.is_file():
            raise FileNotFoundError(f"No model file {str(file)!r}")
    try:
        with zipfile.ZipFile(file) as archive:  # a path or a binary file object, as SB3 reads it
            data = json.loads(archive.read("data"))
            archive.getinfo("policy.pth")
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as error:
        raise ValueError(f"{file} is not a saved SB3 model ({error}): give the zip that model.save() wrote") from None
    finally:
        if isinstance(file, io.IOBase):
            file.seek(start)  # SB3's load reads it from there
    if not isinstance(data, dict):
        raise ValueError(f"{file} is not a saved SB3 model (its 'data' is not a JSON object)")
    return data
