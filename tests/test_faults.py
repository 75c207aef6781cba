"""Fault injection: killed, concurrent and failing dataset builds, damaged datasets, and atomic checkpoint saves.

A killed build runs in a subprocess that patches Minari's HDF5 writer (or ``os.rename``) to send itself SIGKILL at
a known point: at a chunk boundary, in the middle of a chunk (the HDF5 file open for writing), or between the two
renames that replace a dataset. The builds use ``ToyPointMass-v0`` (20-step episodes) with ``--chunk-steps 60``:
200 transitions are 10 episodes, written in chunks of 3, 3, 3 and 1 episodes.
"""

from __future__ import annotations

import errno
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
import torch as th
from minari.dataset._storages import hdf5_storage
from stable_baselines3 import SAC
from stable_baselines3.common import save_util
from stable_baselines3.common.logger import configure

import sb3_dasp.evaluation as evaluation
from sb3_dasp.common.atomic import AtomicWriteError, atomic_append, atomic_save, atomic_write
from sb3_dasp.datasets import DatasetBusyError, DatasetIntegrityError, DatasetNotFoundError, resolve_dataset
from sb3_dasp.datasets.__main__ import main
from sb3_dasp.datasets.publish import DatasetLock
from tests.helpers import tiny_sac

REPO = Path(__file__).resolve().parent.parent
DATASET_ID = "t/point/k-v0"
BUILD = ["collect", "ToyPointMass-v0", "--dataset-id", DATASET_ID, "--n-envs", "1", "--chunk-steps", "60"]

#: Run the CLI in a subprocess whose writer kills it (``kill``) or waits for a line on stdin (``pause``).
#: argv: what (chunk: before the n-th chunk write; episode: before the n-th episode write, inside a chunk;
#: rename: at the rename of the staging folder into place; pause: at the first chunk), n, then the CLI's arguments.
SCRIPT = """
import os, signal, sys
import tests.toy_envs
from minari.dataset._storages import hdf5_storage
from sb3_dasp.datasets.__main__ import main

what, n, argv = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
calls = [0]
# Ctrl-C raises KeyboardInterrupt, as in a terminal, also where the tests run in the background (which ignores SIGINT)
signal.signal(signal.SIGINT, signal.default_int_handler)

def at_call(original, when):
    def patched(*args, **kwargs):
        calls[0] += 1
        if when(*args):
            if what == "pause":
                print("ready", flush=True)
                sys.stdin.readline()
            else:
                os.kill(os.getpid(), signal.SIGKILL)
        return original(*args, **kwargs)
    return patched

nth = lambda *args: calls[0] == n
if what in ("chunk", "pause"):
    hdf5_storage.HDF5Storage.update_episodes = at_call(hdf5_storage.HDF5Storage.update_episodes, nth)
elif what == "episode":
    hdf5_storage._add_episode_to_group = at_call(hdf5_storage._add_episode_to_group, nth)
elif what == "rename":
    os.rename = at_call(os.rename, lambda source, target: ".tmp-" in os.path.basename(source))
main(argv)
"""


def run_build(what: str, n: int, *argv: str) -> subprocess.CompletedProcess:
    """Run :data:`SCRIPT` to completion (or to its death) in the repository root."""
    command = [sys.executable, "-c", SCRIPT, what, str(n), *argv]
    return subprocess.run(command, cwd=REPO, capture_output=True, text=True)


def folder(dataset_id: str = DATASET_ID) -> Path:
    """Folder holding a dataset and its build's hidden files."""
    return Path(os.environ["MINARI_DATASETS_PATH"], dataset_id).parent


def build(size: int, seed: int = 0, *extra: str) -> minari.MinariDataset:
    """Build the dataset in this process, through the CLI."""
    main([*BUILD, "--size", str(size), "--seed", str(seed), *extra])
    return minari.load_dataset(DATASET_ID)


def arrays(dataset: minari.MinariDataset) -> list[np.ndarray]:
    return [array for episode in dataset.iterate_episodes() for array in (episode.observations, episode.actions)]


def only_published(dataset_id: str = DATASET_ID) -> None:
    """The dataset's folder holds the dataset and the namespace file, and no build leftover."""
    assert sorted(path.name for path in folder(dataset_id).iterdir()) == [
        Path(dataset_id).name,
        "namespace_metadata.json",
    ]


@pytest.mark.parametrize(("what", "n"), [("chunk", 3), ("episode", 8)], ids=["chunk-boundary", "mid-chunk"])
def test_killed_collect_leaves_no_dataset_and_next_build_cleans_up(
    what: str, n: int, caplog: pytest.LogCaptureFixture
) -> None:
    # Killed before its 3rd chunk (120 transitions on disk), or writing the 2nd episode of its 3rd chunk.
    killed = run_build(what, n, *BUILD, "--size", "200")
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert DATASET_ID not in minari.list_local_datasets()
    with pytest.raises(DatasetNotFoundError):
        resolve_dataset(DATASET_ID, download=False)
    leftovers = sorted(path.name for path in folder().iterdir() if path.name.startswith("."))
    assert len(leftovers) == 2 and leftovers[0] == ".k-v0.lock" and leftovers[1].startswith(".k-v0.tmp-")
    dead_pid = (folder() / ".k-v0.lock").read_text().strip()

    with caplog.at_level(logging.WARNING):
        dataset = build(200)
    assert dataset.total_steps == 200 and dataset.total_episodes == 10
    assert f"from process {dead_pid}, which is gone" in caplog.text
    assert f"Removed {folder() / leftovers[1]}, left by an interrupted build" in caplog.text
    only_published()


def test_killed_force_rebuild_keeps_the_old_dataset() -> None:
    old = arrays(build(100, seed=1))
    killed = run_build("episode", 5, *BUILD, "--size", "200", "--force")
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    kept = resolve_dataset(DATASET_ID, download=False)
    assert kept.total_steps == 100
    for x, y in zip(arrays(kept), old, strict=True):
        np.testing.assert_array_equal(x, y)
    assert build(200, 2, "--force").total_steps == 200
    only_published()


def test_kill_between_the_renames_is_undone_by_the_next_build(caplog: pytest.LogCaptureFixture) -> None:
    old = arrays(build(100, seed=1))
    killed = run_build("rename", 0, *BUILD, "--size", "200", "--force")
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    # The old dataset was moved aside, the new one not yet renamed in: nothing loads until the next build.
    assert any(path.name.startswith(".k-v0.old-") for path in folder().iterdir())
    with pytest.raises(DatasetNotFoundError, match=r"previous version waits at .*\.k-v0\.old-.* restores it first"):
        resolve_dataset(DATASET_ID, download=False)
    with caplog.at_level(logging.WARNING), pytest.raises(SystemExit) as refused:
        build(200)  # without --force: restores the old dataset, then refuses to replace it
    assert refused.value.code == 2
    assert f"Restored the previous {DATASET_ID!r}" in caplog.text
    for x, y in zip(arrays(resolve_dataset(DATASET_ID, download=False)), old, strict=True):
        np.testing.assert_array_equal(x, y)
    only_published()


def test_concurrent_builds_of_one_id_one_refused(capsys: pytest.CaptureFixture) -> None:
    command = [sys.executable, "-c", SCRIPT, "pause", "1", *BUILD, "--size", "200"]
    first = subprocess.Popen(command, cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert first.stdout.readline() == "ready\n"  # it holds the lock and is writing its first chunk
        for extra in ([], ["--force"]):
            with pytest.raises(SystemExit) as refused:
                build(100, 0, *extra)
            message = capsys.readouterr().err
            assert refused.value.code == 1
            assert f"{DATASET_ID!r} is being built by process {first.pid}" in message
        first.stdin.write("go\n")
        first.stdin.close()
        assert first.wait() == 0
    finally:
        if first.poll() is None:
            first.kill()
    dataset = resolve_dataset(DATASET_ID, download=False)
    assert dataset.total_steps == 200 and dataset.storage.metadata["provenance"]["size"] == 200
    only_published()


def test_interrupted_build_publishes_nothing() -> None:
    command = [sys.executable, "-c", SCRIPT, "pause", "2", *BUILD, "--size", "200"]
    pipes = {"stdin": subprocess.PIPE, "stdout": subprocess.PIPE, "stderr": subprocess.PIPE}
    build = subprocess.Popen(command, cwd=REPO, text=True, **pipes)
    try:
        assert build.stdout.readline() == "ready\n"  # one chunk written, the second one waits for a line on stdin
        build.send_signal(signal.SIGINT)  # Ctrl-C
        _, err = build.communicate()
    finally:
        if build.poll() is None:
            build.kill()
    assert build.returncode == 130 and f"interrupted: {DATASET_ID} was not published" in err
    assert sorted(path.name for path in folder().iterdir()) == ["namespace_metadata.json"]


def test_lock_in_process_names_the_holder() -> None:
    lock = DatasetLock(DATASET_ID)
    folder().mkdir(parents=True)
    with lock:
        assert lock.path.read_text() == f"{os.getpid()}\n"
        with pytest.raises(DatasetBusyError, match=rf"'{DATASET_ID}' is being built by process {os.getpid()}"):
            DatasetLock(DATASET_ID).acquire()
    assert not lock.path.exists()


def test_leftovers_of_dead_builds_are_removed(caplog: pytest.LogCaptureFixture) -> None:
    build(100)
    stale = [folder() / ".k-v0.tmp-99999999-00000000", folder() / ".k-v0.old-99999999-00000001"]
    stale.append(folder() / ".other-v0.tmp-99999999-00000002")  # a dead build of another id of the folder
    for path in stale:
        (path / "data").mkdir(parents=True)
    (folder() / ".other-v0.lock").write_text("99999999\n")
    with caplog.at_level(logging.WARNING):
        assert build(60, 0, "--force").total_steps == 60
    assert all(not path.exists() for path in stale)
    assert f"Removed {stale[0]}, left by an interrupted build of {DATASET_ID!r} (process 99999999)" in caplog.text
    assert f"Removed {stale[1]}, the replaced version" in caplog.text
    assert f"Removed {stale[2]}, left by an interrupted build of 't/point/other-v0'" in caplog.text
    assert "Took over the lock" in caplog.text and "'t/point/other-v0' from process 99999999" in caplog.text
    only_published()


# Messages


def test_not_found_names_the_dataset_id_flag() -> None:
    with pytest.raises(DatasetNotFoundError, match=r"collect ENV_ID --policy POLICY --dataset-id t/point/none-v0"):
        resolve_dataset("t/point/none-v0", download=False)
    with pytest.raises(DatasetNotFoundError, match=r"--dataset-id t/point/none-v0`.*'t/point/none' has no version"):
        resolve_dataset("t/point/none", download=False)


def test_id_without_version_names_the_form(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as error:
        main(["collect", "ToyPointMass-v0", "--dataset-id", "t/hopper/x", "--size", "10"])
    message = capsys.readouterr().err
    assert error.value.code == 2
    assert "'t/hopper/x' has no version" in message
    assert "use the form 'namespace/name-v0', e.g. 't/hopper/x-v0'" in message
    assert "Traceback" not in message


def test_disk_full_during_collect_names_the_path_and_leaves_nothing(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    update = hdf5_storage.HDF5Storage.update_episodes
    calls = []

    def full(self, episodes):  # the second chunk finds the disk full
        calls.append(1)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return update(self, episodes)

    monkeypatch.setattr(hdf5_storage.HDF5Storage, "update_episodes", full)
    with pytest.raises(SystemExit) as error:
        build(200)
    message = capsys.readouterr().err
    assert error.value.code == 1 and "the disk is full" in message
    assert f"Could not write dataset {DATASET_ID!r} at {folder()}/.k-v0.tmp-" in message
    assert sorted(path.name for path in folder().iterdir()) == ["namespace_metadata.json"]
    monkeypatch.setattr(hdf5_storage.HDF5Storage, "update_episodes", update)
    assert build(200).total_steps == 200  # the failed build left nothing that counts as "already exists"


def test_unwritable_datasets_root_names_the_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    (tmp_path / "file").write_text("not a folder")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "file" / "datasets"))
    with pytest.raises(SystemExit) as error:
        build(20)
    message = capsys.readouterr().err
    assert error.value.code == 1 and f"{tmp_path / 'file'}" in message and "Traceback" not in message


def test_missing_episode_group_names_dataset_and_file(capsys: pytest.CaptureFixture) -> None:
    path = build(100).storage.data_path / "main_data.hdf5"
    with h5py.File(path, "a") as file:
        del file["episode_2"]
    with pytest.raises(DatasetIntegrityError, match=rf"'{DATASET_ID}'.*{path} lacks 1 of its 5 episode groups"):
        resolve_dataset(DATASET_ID)
    with pytest.raises(SystemExit) as error:
        main(["subset", DATASET_ID, "--dataset-id", "t/point/part-v0", "--size", "10"])
    assert error.value.code == 2 and str(path) in capsys.readouterr().err


def test_damaged_or_partial_datasets_name_dataset_and_file() -> None:
    dataset = build(100)
    path = dataset.storage.data_path / "main_data.hdf5"
    # A partial dataset of an earlier version: complete as far as Minari can tell, but short of its size.
    provenance = dataset.storage.metadata["provenance"]
    dataset.storage.update_metadata({"provenance": {**provenance, "size": 300}})
    with pytest.raises(DatasetIntegrityError, match=rf"'{DATASET_ID}'.* holds 100 transitions but was built for 300"):
        resolve_dataset(DATASET_ID)
    dataset.storage.update_metadata({"provenance": provenance})
    with path.open("r+b") as file:  # an HDF5 file cut short by a kill
        file.truncate(path.stat().st_size // 2)
    with pytest.raises(DatasetIntegrityError, match=rf"'{DATASET_ID}': cannot read {path}"):
        resolve_dataset(DATASET_ID)
    (path.parent / "metadata.json").write_text('{"total_episodes": 5, "tot')  # metadata cut short
    with pytest.raises(DatasetIntegrityError, match=rf"'{DATASET_ID}' at .* cannot be loaded"):
        resolve_dataset(DATASET_ID)


# Atomic saves


def test_callback_checkpoint_failing_mid_write_keeps_the_old_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    model = tiny_sac()
    model.set_logger(configure(None, []))
    scripted = iter([[-5.0], [-1.0]])
    monkeypatch.setattr(evaluation, "evaluate_policy", lambda *args, **kwargs: (next(scripted), [5]))
    callback = evaluation.NormalizedEvalCallback(
        gym.make("Pendulum-v1"), eval_freq=1, best_model_save_path=str(tmp_path), verbose=0
    )
    callback.init_callback(model)
    assert callback.on_step()
    before = {name: (tmp_path / name).read_bytes() for name in ("last_model.zip", "best_model.zip")}
    saved_weights = SAC.load(tmp_path / "last_model.zip").policy.state_dict()

    with th.no_grad():  # the next checkpoints would differ
        next(model.policy.parameters()).add_(1.0)
    torch_save = save_util.th.save

    def failing(obj, file, *args, **kwargs):  # the archive is half written when this fails
        torch_save(obj, file, *args, **kwargs)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(save_util.th, "save", failing)
    with pytest.raises(AtomicWriteError, match=rf"Could not write {tmp_path / 'last_model.zip'}: the disk is full"):
        callback.on_step()
    assert {name: (tmp_path / name).read_bytes() for name in before} == before
    assert sorted(os.listdir(tmp_path)) == ["best_model.zip", "last_model.zip"]
    loaded = SAC.load(tmp_path / "last_model.zip").policy.state_dict()
    assert all(th.equal(loaded[key], saved_weights[key]) for key in saved_weights)


def test_atomic_write_interrupted_keeps_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "results.json"
    target.write_text("old")
    with pytest.raises(KeyboardInterrupt), atomic_write(target, "w") as file:
        file.write("half of the new")
        raise KeyboardInterrupt
    assert target.read_text() == "old" and os.listdir(tmp_path) == ["results.json"]
    read_only = r"Could not write .*results.json: the file system is read-only"
    with pytest.raises(AtomicWriteError, match=read_only) as error, atomic_write(target):
        raise OSError(errno.EROFS, "Read-only file system")
    assert error.value.errno == errno.EROFS and error.value.filename == str(target)
    assert target.read_text() == "old"


def test_atomic_save_sb3_suffix_mode_and_stale_temporaries(tmp_path: Path) -> None:
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / "models" / f".model.zip.{dead.stdout.strip()}.0123abcd.tmp"
    stale.parent.mkdir()
    stale.write_bytes(b"left by a killed writer")
    model = tiny_sac()
    assert atomic_save(tmp_path / "models" / "model", model.save, default_suffix="zip") == stale.parent / "model.zip"
    assert sorted(os.listdir(stale.parent)) == ["model.zip"]  # SB3's suffix, and the stale temporary removed
    SAC.load(stale.parent / "model.zip")
    umask = os.umask(0)
    os.umask(umask)
    assert (stale.parent / "model.zip").stat().st_mode & 0o777 == 0o666 & ~umask


def test_atomic_append_adds_whole_lines_or_nothing(tmp_path, monkeypatch):
    log = tmp_path / "results.jsonl"
    atomic_append(log, '{"a": 1}\n')
    atomic_append(log, '{"b": 2}\n')
    assert log.read_text() == '{"a": 1}\n{"b": 2}\n'

    def full_disk(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(AtomicWriteError, match="results.jsonl: the disk is full"):
        atomic_append(log, '{"c": 3}\n')
    assert log.read_text() == '{"a": 1}\n{"b": 2}\n' and sorted(p.name for p in tmp_path.iterdir()) == [log.name]
