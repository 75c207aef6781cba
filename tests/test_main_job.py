"""The README's main job (``scripts/main_job.py``), at a tiny budget: offline data, reproducible, no overwrite."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

from tests.helpers import collect

MAIN_JOB = Path(__file__).resolve().parents[1] / "scripts" / "main_job.py"
TINY = ["--steps", "30", "--pretrain-steps", "20", "--collect", "1000", "--episodes", "2"]


def run_main_job(out: Path, datasets: Path, *args: str) -> subprocess.CompletedProcess:
    # the remote unreachable, as on this project's machines: the job then builds its data (with a network it would
    # download the real dataset instead)
    env = {**os.environ, "MINARI_DATASETS_PATH": str(datasets), "HF_ENDPOINT": "https://127.0.0.1:1"}
    return subprocess.run(
        [sys.executable, str(MAIN_JOB), *TINY, *args, "--out", str(out)], env=env, capture_output=True, text=True
    )


def test_main_job_builds_its_data_offline_and_repeats_its_numbers(tmp_path):
    summaries = []
    for run in ("a", "b"):  # each from scratch: its own dataset folder, built offline
        done = run_main_job(tmp_path / run, tmp_path / f"minari-{run}")
        assert done.returncode == 0, done.stderr
        assert "Data: local/hopper/medium-v0, built now" in done.stdout
        summary = json.loads((tmp_path / f"{run}.json").read_text())
        assert (tmp_path / f"{run}.zip").exists() and summary["model"] == f"{tmp_path / run}.zip"
        summaries.append({k: v for k, v in summary.items() if k not in ("minutes", "model")})
    assert summaries[0] == summaries[1]  # same seed: same data, same training, same seeded evaluation
    assert summaries[0]["gradient_steps"] == 30 and math.isfinite(summaries[0]["normalized_score"])
    # the package's default DASP model at its weight
    assert "dasp_alpha=1, dasp_forward_model='residual'" in summaries[0]["settings"]

    again = run_main_job(tmp_path / "a", tmp_path / "minari-a")
    assert again.returncode != 0 and f"{tmp_path / 'a'}.zip and {tmp_path / 'a'}.json exist(s)" in again.stderr
    # the data built earlier, and every setting of the job's own
    flags = ["--alpha", "0.5", "--forward-model", "latent", "--num-samples", "1", "--precision", "fp32", "--seed", "1"]
    other_size = run_main_job(tmp_path / "c", tmp_path / "minari-a", "--collect", "2000", "--steps", "1", *flags)
    assert other_size.returncode == 0, other_size.stderr
    assert "built earlier with 1000 transitions, not --collect 2000: it is used as it is" in other_size.stdout
    assert f"Saved the model to {tmp_path / 'c'}.zip and this summary to {tmp_path / 'c'}.json" in other_size.stdout
    summary = json.loads((tmp_path / "c.json").read_text())
    assert summary["settings"] == (
        "preset hopper-medium with num_samples=1, dasp_alpha=0.5, dasp_forward_model='latent'"
    )
    assert summary["precision"] == "fp32" and summary["gradient_steps"] == 1


def test_main_job_refuses_what_it_cannot_evaluate_before_training(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    collect("Pendulum-v1", "test/pendulum/random-v0", n_steps=50)
    other_env = run_main_job(tmp_path / "p", tmp_path / "minari", "--dataset", "test/pendulum/random-v0")
    assert other_env.returncode != 0
    assert "--dataset test/pendulum/random-v0: its environment is Pendulum-v1, while the job" in other_env.stderr
    no_episodes = run_main_job(tmp_path / "q", tmp_path / "minari", "--episodes", "0")
    assert no_episodes.returncode != 0 and "--episodes 0: the job evaluates its model" in no_episodes.stderr
    (tmp_path / "r.json").write_text("{}")  # an earlier summary, without its model
    summary_left = run_main_job(tmp_path / "r", tmp_path / "minari")
    assert summary_left.returncode != 0 and f"{tmp_path / 'r'}.json exist(s): pass another --out" in summary_left.stderr
    assert (tmp_path / "r.json").read_text() == "{}" and not (tmp_path / "r.zip").exists()
    assert not any(tmp_path.glob("*.zip"))
