"""The benchmark runner on tiny Hopper-v5 datasets: grid, resume, outputs, the TD3+BC anchor and Ray."""

from __future__ import annotations

import csv
import importlib.util
import json
import shutil
import sys
from pathlib import Path

import gymnasium
import minari
import numpy as np
import pytest
import torch as th

from benchmarks import common, data_digest, grid, k_fidelity, load_speed, oos_eval, q_quality, report, run
from benchmarks.presets import ALPHA_STUDY, BASELINES, DASP_CONFIG
from sb3_dasp import DASP, EDAC, RORL, SACN
from sb3_dasp.dasp.dasp import DASP_ALPHAS
from sb3_dasp.dasp.density import DEFAULT_FORWARD_MODEL
from sb3_dasp.evaluation import NormalizedEvalCallback
from sb3_dasp.presets import AUTHORS_DASP_LAMBDA, preset
from tests.helpers import HOPPER_REFS, collect

TINY = ["--budget", "40", "--eval-freq", "20", "--eval-episodes", "1", "--n-critics", "2", "--pretrain-steps", "5"]


@pytest.fixture
def hopper_ids() -> list[str]:
    ids = ["test/hopper/random-v0", "test/hopper/random-v1"]
    for seed, dataset_id in enumerate(ids):
        collect("Hopper-v5", dataset_id, n_steps=300, seed=seed, **HOPPER_REFS)
    return ids


def _results(out: Path) -> dict[Path, float]:
    return {path: path.stat().st_mtime_ns for path in (out / "cells").rglob(common.RESULT_FILE)}


def test_grid_outputs_and_resume(hopper_ids, tmp_path, capsys):
    out = tmp_path / "out"
    common = ["--datasets", *hopper_ids, "--configs", "dasp-k2", "sacn", "--workers", "1", "--threads", "2", *TINY]
    common += ["--out", str(out)]
    argv = [*common, "--seeds", "0"]
    text = run.main(argv)
    finished = _results(out)
    assert len(finished) == 4
    with open(out / "evaluations.csv") as file:
        rows = list(csv.DictReader(file))
    assert len(rows) == 4 * 2
    assert {row["step"] for row in rows} == {"20", "40"}
    assert {(row["dataset"], row["config"]) for row in rows} == {
        (d, c) for d in hopper_ids for c in ("dasp-k2", "sacn")
    }
    assert (out / "results.md").read_text() == text
    assert "| test/hopper/random-v0 | dasp-k2 | 1 |" in text and "Best score (online pick)" in text
    assert {path.name for path in out.glob("*.png")} == {
        "curves_test__hopper__random-v0.png",
        "curves_test__hopper__random-v1.png",
        "bars_last_score.png",
    }
    assert not (out / "oos.csv").exists()
    assert {json.loads(path.read_text())["resolved_precision"] for path in finished} == {"fp32"}
    commit = grid.code_commit()  # this checkout's (None outside git)
    assert {json.loads(path.read_text())["commit"] for path in finished} == {commit}
    assert f"Code (the last run of each cell): {commit or 'not recorded'}\n" in text
    # the critics' fit: a row per dataset, never two datasets pooled in one
    fits = q_quality.main([str(out), "--states", "20", "--configs", "sacn"])
    assert all(f"| {out} | {dataset} | fp32 | sacn | 1 |" in fits for dataset in hopper_ids)

    capsys.readouterr()
    report_written = (out / "results.md").stat().st_mtime_ns
    text = run.main([*common, "--seeds", "0", "--configs", "sacn"])  # a narrower command, finished too
    assert "2 of 2 cells finished already, 0 to run" in capsys.readouterr().out
    assert text.startswith(f"Nothing ran: the files under {out} are left as they are") and "| sacn | 1 |" in text
    assert _results(out) == finished and (out / "results.md").stat().st_mtime_ns == report_written

    text = run.main([*common, "--seeds", "0", "1", "--report-only"])
    assert "4 of 8 cells finished" in text and _results(out) == finished
    assert "not in this report" not in text
    # a report of part of the folder names the cells it leaves out
    part = ["--datasets", hopper_ids[0], "--configs", "sacn", "--seeds", "0", "--threads", "2", *TINY]
    text = run.main([*part, "--out", str(out), "--report-only"])
    others = (
        "test/hopper/random-v0 dasp-k2 seed0, test/hopper/random-v1 dasp-k2 seed0, test/hopper/random-v1 sacn seed0"
    )
    assert f"Also under this folder, not in this report (another command's cells): {others}." in text
    with pytest.raises(ValueError, match="other settings"):
        run.main([*argv, "--budget", "20"])


def test_the_authors_dasp_model_is_trained_jointly_in_a_grid(hopper_ids, tmp_path):
    argv = ["--datasets", hopper_ids[0], "--configs", "dasp-k2-authors", "dasp-k2", "--seeds", "0", "--workers", "1"]
    run.main([*argv, *TINY, "--out", str(tmp_path)])
    folders = {config: next((tmp_path / "cells").rglob(f"{config}/seed0")) for config in ("dasp-k2-authors", "dasp-k2")}
    kwargs = {name: json.loads((f / common.RESULT_FILE).read_text())["config_kwargs"] for name, f in folders.items()}
    assert "dasp_pretrain_steps" not in kwargs["dasp-k2-authors"] and kwargs["dasp-k2"]["dasp_pretrain_steps"] == 5
    model = DASP.load(folders["dasp-k2-authors"] / "last_model.zip")
    assert model.policy.dasp_model_kind == "authors" and model.pretrain_steps == 0


class Stop(Exception):
    """The machine going away in the middle of a cell."""


def test_a_stopped_cell_goes_on_as_if_never_stopped(hopper_ids, tmp_path, monkeypatch):
    argv = ["--datasets", hopper_ids[0], "--configs", "rorl-k2", "--seeds", "0", "--workers", "1", *TINY]
    run.main([*argv, "--out", str(tmp_path / "alone")])
    save_model = NormalizedEvalCallback._save_model

    def stop_after_the_first_evaluation(self, name):
        save_model(self, name)
        if name == "last_model.zip" and self.num_timesteps == 20:
            raise Stop

    with monkeypatch.context() as patch, pytest.raises(Stop):
        patch.setattr(NormalizedEvalCallback, "_save_model", stop_after_the_first_evaluation)
        run.main([*argv, "--out", str(tmp_path / "stopped")])
    cell = next((tmp_path / "stopped" / "cells").rglob("seed0"))
    assert not (cell / common.RESULT_FILE).exists() and (cell / grid.CELL_SETTINGS_FILE).exists()
    run.main([*argv, "--out", str(tmp_path / "stopped")])

    def outcome(name: str) -> tuple[dict, th.Tensor]:
        folder = next((tmp_path / name / "cells").rglob("seed0"))
        model = RORL.load(folder / "last_model.zip")
        params = th.cat([p.detach().flatten() for p in model.policy.parameters()])
        return json.loads((folder / common.RESULT_FILE).read_text()), params

    (alone, alone_params), (resumed, resumed_params) = outcome("alone"), outcome("stopped")
    assert alone["resumed_from"] == 0 and resumed["resumed_from"] == 20
    assert alone["cell_train_seconds"] == alone["train_seconds"]
    # stopped after its model, before its train_time.json: the first run's time is unknown, and the report says so
    assert resumed["cell_train_seconds"] is None and resumed["cell_steps_per_second"] is None
    assert grid.cell_speed(resumed) == (resumed["steps_per_second"], False)
    assert "\\* Steps/s of the last run only" in report.markdown_tables([resumed])
    assert resumed["evaluations"] == alone["evaluations"] and len(alone["evaluations"]) == 2
    assert th.equal(resumed_params, alone_params)

    (cell / common.RESULT_FILE).unlink()  # stopped once more, then picked up by a run with other settings
    # the message names only what differs
    with pytest.raises(ValueError, match=r"other settings \(found, now\): \{'settings.eval_episodes': \(1, 2\)\};"):
        run.main([*argv, "--eval-episodes", "2", "--out", str(tmp_path / "stopped")])
    (cell / grid.CELL_SETTINGS_FILE).unlink()  # a cell of an older run, which wrote no settings: refused, kept
    with pytest.raises(ValueError, match="left a model but no cell_settings.json, so its settings cannot be checked"):
        run.main([*argv, "--out", str(tmp_path / "stopped")])
    assert (cell / "last_model.zip").exists() and (cell / "evaluations.npz").exists()
    shutil.rmtree(cell)  # as the message says: the cell starts again
    run.main([*argv, "--out", str(tmp_path / "stopped")])
    assert json.loads((cell / common.RESULT_FILE).read_text())["resumed_from"] == 0


def test_a_stopped_cell_counts_the_time_of_all_its_runs(hopper_ids, tmp_path, monkeypatch):
    argv = ["--datasets", hopper_ids[0], "--configs", "rorl-k2", "--seeds", "0", "--workers", "1", *TINY]
    argv += ["--out", str(tmp_path)]
    write_time = grid.TrainClock._on_step

    def stop_after_the_first_evaluation(self):
        write_time(self)
        if self.num_timesteps == 20:
            raise Stop

    with monkeypatch.context() as patch, pytest.raises(Stop):
        patch.setattr(grid.TrainClock, "_on_step", stop_after_the_first_evaluation)
        run.main(argv)
    cell = next((tmp_path / "cells").rglob("seed0"))
    first = json.loads((cell / grid.TRAIN_TIME_FILE).read_text())
    assert first["step"] == 20 and first["train_seconds"] > 0
    run.main(argv)
    result = json.loads((cell / common.RESULT_FILE).read_text())
    assert result["resumed_from"] == 20
    assert result["cell_train_seconds"] == first["train_seconds"] + result["train_seconds"]
    assert result["cell_steps_per_second"] == 40 / result["cell_train_seconds"]
    assert grid.cell_speed(result) == (result["cell_steps_per_second"], True)
    assert json.loads((cell / grid.TRAIN_TIME_FILE).read_text())["step"] == 40
    assert "*" not in report.markdown_tables([result])


def test_extend_takes_finished_cells_on_to_a_larger_budget(hopper_ids, tmp_path, capsys):
    argv = ["--datasets", hopper_ids[0], "--configs", "rorl-k2", "--seeds", "0", "--workers", "1", *TINY]
    run.main([*argv, "--out", str(tmp_path / "short")])
    longer = [*argv, "--budget", "60", "--out", str(tmp_path / "short")]
    with pytest.raises(ValueError, match="budget.*or --extend to take it on to the new budget"):
        run.main(longer)
    capsys.readouterr()
    run.main([*longer, "--extend"])
    assert "0 of 1 cells finished already, 1 to run (1 of them going on to 60 steps)" in capsys.readouterr().out
    run.main([*argv, "--budget", "60", "--out", str(tmp_path / "long")])  # the larger budget from the start

    def outcome(name: str) -> tuple[dict, th.Tensor]:
        folder = next((tmp_path / name / "cells").rglob("seed0"))
        params = th.cat([p.detach().flatten() for p in RORL.load(folder / "last_model.zip").policy.parameters()])
        return json.loads((folder / common.RESULT_FILE).read_text()), params

    (extended, extended_params), (long, long_params) = outcome("short"), outcome("long")
    assert extended["resumed_from"] == 40 and extended["settings"]["budget"] == 60
    assert extended["evaluations"] == long["evaluations"] and len(long["evaluations"]) == 3
    assert th.equal(extended_params, long_params)
    with pytest.raises(ValueError, match="was run with other settings"):  # no shrinking
        run.main([*argv, "--extend", "--out", str(tmp_path / "short")])
    (next((tmp_path / "long" / "cells").rglob("seed0")) / grid.CELL_SETTINGS_FILE).unlink()  # an older cell
    with pytest.raises(ValueError, match="cannot go on to --budget 80: .*cell_settings.json"):
        run.main([*argv, "--budget", "80", "--extend", "--out", str(tmp_path / "long")])


def test_workers_and_oos(hopper_ids, tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["--datasets", hopper_ids[0], "--configs", "sacn", "--seeds", "0", "1", "--workers", "2", "--oos"]
    text = run.main([*argv, "--oos-episodes", "1", "--oos-start-step", "3", *TINY, "--out", str(out)])
    assert len(_results(out)) == 2
    with open(out / "oos.csv") as file:
        rows = list(csv.DictReader(file))
    assert len(rows) == 2 * 7 and {row["mode"] for row in rows} == {"", "freeze", "push"}
    assert all(float(row["perturbed_fraction"]) == (row["mode"] != "") for row in rows)
    assert "perturbation after 3 agent steps" in text
    assert "| test/hopper/random-v0 | sacn | 2 |" in text and "push large" in text
    assert " (2; 1.00) |" in text  # both seeds reached the perturbation, in every episode

    # the final models again, with another perturbation step
    text = oos_eval.main([str(out), "--start-step", "1", "--episodes", "1"])
    assert "perturbation after 1 agent steps" in text and "| test/hopper/random-v0 | sacn | 2 |" in text
    with open(out / "oos-step1.csv") as file:
        assert len(list(csv.DictReader(file))) == 2 * 7
    assert (out / "oos-step1.md").read_text() == text
    with pytest.raises(SystemExit, match="overwrite .*oos-step1.csv, .*oos-step1.md: pass --overwrite"):
        oos_eval.main([str(out), "--start-step", "1", "--episodes", "1"])
    with pytest.raises(SystemExit, match="No finished cells"):
        oos_eval.main([str(tmp_path / "empty"), "--start-step", "1"])
    with pytest.raises(SystemExit, match=r"No finished cells with configs \['dasp'\]"):
        oos_eval.main([str(out), "--start-step", "2", "--configs", "dasp"])
    assert "| sacn | 2 |" in oos_eval.main([str(out), "--start-step", "2", "--episodes", "1", "--configs", "sacn"])
    # a tagged report beside the earlier one; a cell whose model was not kept is named and left out
    seed1 = next((out / "cells").rglob("seed1"))
    (seed1 / "last_model.zip").rename(seed1 / "kept.zip")
    text = oos_eval.main([str(out), "--start-step", "1", "--episodes", "1", "--tag", "later"])
    assert "final models of 1 cells (left out, their models not kept: test/hopper/random-v0 sacn seed 1)" in text
    assert (out / "oos-step1-later.md").read_text() == text and "| sacn | 1 |" in text
    assert "| sacn | 2 |" in (out / "oos-step1.md").read_text()
    (seed1 / "kept.zip").rename(seed1 / "last_model.zip")
    with pytest.raises(SystemExit):  # a tag that would name another folder
        oos_eval.main([str(out), "--start-step", "1", "--tag", "../later"])
    assert "--tag '../later': use letters" in capsys.readouterr().err
    oos_eval.main([str(out), "--start-step", "1", "--episodes", "1", "--tag", "v1.5"])  # a dot ends no suffix
    assert {"oos-step1-v1.5.csv", "oos-step1-v1.5.md"} <= {path.name for path in out.iterdir()}
    # a cell whose final model is past its result's budget (being extended) is refused before any evaluation
    model_zip = next((out / "cells").rglob("seed0")) / "last_model.zip"
    saved = model_zip.read_bytes()
    model = SACN.load(model_zip)
    model.num_timesteps += 20
    model.save(model_zip)
    with pytest.raises(SystemExit, match=r"not at their results' budgets: .*seed0 \(model at step 60, result at 40\)"):
        oos_eval.main([str(out), "--start-step", "1", "--episodes", "1", "--overwrite"])
    with pytest.raises(SystemExit, match=r"its model is at step 60 and its evaluations.npz has no row at that step"):
        q_quality.main([str(out), "--states", "50", "--out", str(tmp_path / "ahead.md")])  # Q and score of one step
    model_zip.write_bytes(saved)

    # the critics' fit to the data's returns-to-go
    text = q_quality.main([str(out), "--states", "50"])
    assert "| test/hopper/random-v0 | fp32 | sacn | 2 |" in text and (out / "q_quality.md").read_text() == text
    with pytest.raises(SystemExit, match="overwrite .*q_quality.md: pass --overwrite"):
        q_quality.main([str(out), "--states", "50"])
    rerun = q_quality.main([str(out), "--states", "50", "--overwrite"])
    assert rerun.endswith(text.split("\n", 1)[1]) and (out / "q_quality.md").read_text() == rerun
    (next((out / "cells").rglob(common.RESULT_FILE))).unlink()  # a cell stopped after its last evaluation
    text = q_quality.main([str(out), "--states", "50", "--unfinished", "--out", str(tmp_path / "unfinished.md")])
    assert "| fp32 | sacn | 2 | 40/40 |" in text
    with pytest.raises(SystemExit, match="No SB3 cells"):
        q_quality.main([str(out), "--configs", "dasp", "--out", str(tmp_path / "none.md")])
    text = q_quality.main([str(out), "--states", "50", "--episodes", "1", "--out", str(tmp_path / "own.md")])
    row = next(line for line in text.splitlines() if line.startswith(f"| {out} |"))
    assert "| Entropy part E | Q - G - E | Q on own episodes | their return | Bias | Corr |" in text
    assert row.count("|") == 18
    with pytest.raises(SystemExit):
        q_quality.main([str(out), "--episodes", "-1", "--out", str(tmp_path / "bad.md")])


def test_own_episodes_returns(hopper_ids):
    model = SACN("MlpPolicy", dataset=hopper_ids[0], n_critics=2, seed=0)
    env = gymnasium.make("Hopper-v5")
    observations, actions, returns = q_quality.own_episodes(model, env, episodes=2, seed=3)
    # the same first episode again, by hand: a seeded reset and a deterministic policy repeat it
    observation, _ = env.reset(seed=3)
    rewards, done = [], False
    while not done:
        action, _ = model.predict(observation, deterministic=True)
        observation, reward, terminated, truncated, _ = env.step(action)
        rewards.append(reward)
        done = terminated or truncated
    assert terminated  # an untrained hopper falls: every step is kept
    assert returns[0] == pytest.approx(sum(model.gamma**t * r for t, r in enumerate(rewards)))
    assert returns[len(rewards) - 1] == pytest.approx(rewards[-1])
    assert len(observations) == len(actions) == len(returns) > len(rewards)
    assert np.abs(actions).max() <= 1.0


def test_returns_to_go(hopper_ids):
    dataset = minari.load_dataset(hopper_ids[0])
    observations, actions, returns, trajectories = q_quality.returns_to_go(dataset, gamma=0.9)
    episode = next(dataset.iterate_episodes())
    assert episode.terminations[-1]  # a random hopper falls: every step of the episode is kept
    expected = sum(0.9**t * r for t, r in enumerate(episode.rewards))
    assert returns[0] == pytest.approx(expected)
    np.testing.assert_array_equal(observations[0], episode.observations[0])
    assert len(observations) == len(actions) == len(returns) == sum(keep for *_, keep in trajectories)
    assert len(returns) <= dataset.total_steps and len(trajectories) == dataset.total_episodes
    wide = collect("ToyChainWide-v0", "test/chain/wide-v0", n_steps=50)  # actions in [-4, 4]: the critics' scale
    _, actions, _, _ = q_quality.returns_to_go(wide, gamma=0.9)
    raw = np.concatenate([episode.actions for episode in wide.iterate_episodes()])
    np.testing.assert_allclose(actions, raw / 4, rtol=1e-6, atol=1e-7)


def test_entropy_to_go_is_the_soft_targets_entropy_bonus_along_the_data(hopper_dataset):
    model = SACN("MlpPolicy", dataset=hopper_dataset, ent_coef=0.5, n_critics=2, batch_size=16,
                 policy_kwargs=dict(net_arch=[8]), seed=0)  # fmt: skip
    rng = np.random.default_rng(0)
    first, second = rng.normal(size=(4, 11)).astype(np.float32), rng.normal(size=(3, 11)).astype(np.float32)
    trajectories = [(first, True, 3), (second, False, 1)]  # a terminated episode of 3 steps, a truncated one of 2
    entropy = q_quality.entropy_to_go(model, trajectories, 0.9, seed=0)
    th.manual_seed(0)
    with th.no_grad():
        log_prob = model.actor.action_log_prob(th.as_tensor(np.concatenate([first[1:], second[1:]])))[1].numpy()
    h = -0.5 * log_prob.astype(np.float64)  # -alpha log pi at each next state
    expected = [0.9 * h[0] + 0.81 * h[1], 0.9 * h[1], 0.0, 0.9 * h[3] + 0.81 * h[4]]  # no bonus after a termination
    np.testing.assert_allclose(entropy, expected, rtol=1e-6)
    assert float(model.current_ent_coef()) == 0.5


def test_oos_table_leaves_out_unperturbed_seeds():
    def result(seed: int, perturbed: float, decrease: float) -> dict:
        clean = {"mode": None, "level": None, "score": 10.0, "perturbed_fraction": 0.0, "decrease": 0.0}
        rows = [
            {"mode": mode, "level": level, "score": 5.0, "perturbed_fraction": perturbed, "decrease": decrease}
            for mode in ("freeze", "push")
            for level in ("slight", "moderate", "large")
        ]
        evaluations = [{"step": 10, "normalized_score": 10.0}]
        return {"dataset": "d", "config": "c", "seed": seed, "evaluations": evaluations, "steps_per_second": 1.0,
                "oos": [clean, *rows]}  # fmt: skip

    text = report.markdown_tables([result(0, 1.0, 50.0), result(1, 0.0, 0.0)])
    assert "| d | c | 2 | 10.0 ± 0.0 | 50.0 (1; 1.00) |" in text and text.rstrip().endswith("| 0.50 |")
    # a seed with a tenth of its episodes perturbed: its share shows beside the mean it enters
    text = report.markdown_tables([result(0, 1.0, 50.0), result(1, 0.1, 5.0)])
    assert "| 27.5 ± 22.5 (2; 0.55) |" in text
    assert "| - |" in report.markdown_tables([result(0, 0.0, 0.0)])


def test_config_algorithm():
    medium, mix = "local/walker2d/medium-v0", "bench/hopper/expert-random70-v0"
    latent = {"policy_kwargs": {"dasp_forward_model": "latent"}}
    algo, kwargs = common.config_algorithm("dasp", medium)  # the actor term off, as the authors' walker2d-medium
    assert algo is DASP and kwargs == {**preset("walker2d-medium", "dasp"), **latent}
    # a name keeps its meaning when the package's defaults change: the latent model at the authors' lambda
    hopper = common.config_algorithm("dasp", "local/hopper/medium-v0")[1]
    assert hopper == {**preset("hopper-medium", "dasp"), "dasp_alpha": AUTHORS_DASP_LAMBDA, **latent}
    assert common.config_algorithm("rorl-oos", medium) == (RORL, preset("walker2d-medium-oos", "rorl"))
    assert common.config_algorithm("rorl", mix) == (RORL, preset("hopper-medium", "rorl"))  # no preset for the mix
    algo, kwargs = common.config_algorithm("dasp-a0.5-k4-res", medium)
    assert kwargs == {
        **preset("walker2d-medium", "dasp"),
        "dasp_alpha": 0.5,
        "num_samples": 4,
        "policy_kwargs": {"dasp_forward_model": "residual"},
    }
    algo, kwargs = common.config_algorithm("dasp-res-ainit", medium)
    assert kwargs["policy_kwargs"] == {"dasp_forward_model": "residual", "weight_init": "authors"}
    assert common.config_algorithm("rorl-ainit", medium)[1]["policy_kwargs"] == {"weight_init": "authors"}
    authors = {"dasp_model": "authors", "dasp_normalize_states": False}
    assert common.config_algorithm("dasp-k2-authors", medium)[1]["policy_kwargs"] == authors
    assert common.config_algorithm("sacn-norm-ainit", medium) == (
        SACN,
        {"normalize_observations": True, "policy_kwargs": {"weight_init": "authors"}},
    )
    raw = common.config_algorithm("dasp-k2-authors-raw", medium)[1]  # the authors' DASP command: no --norm_input
    assert raw["normalize_observations"] is False and raw["policy_kwargs"] == authors
    assert common.config_algorithm("rorl-raw", medium)[1] == {
        **preset("walker2d-medium", "rorl"),
        "normalize_observations": False,
    }
    assert common.config_algorithm("sacn", medium) == (SACN, {})
    assert common.config_algorithm("edac", medium) == (EDAC, {})
    assert common.config_algorithm("td3bc", medium) is None
    for config, match in (("cql", "Unknown"), ("dasp-res-a10", "Unknown"), ("sacn-k4", "need rorl"),
                          ("rorl-a3", "need dasp"), ("edac-res", "need dasp"), ("rorl-norm", "already"),
                          ("sacn-ainit-norm", "Unknown"), ("rorl-authors", "need dasp"),
                          ("dasp-res-authors", "not the authors'"), ("sacn-raw", "need rorl or dasp"),
                          ("dasp-raw-norm", "Unknown")):  # fmt: skip
        with pytest.raises(ValueError, match=match):
            common.config_algorithm(config, medium)
    with pytest.raises(ValueError, match="No preset for dataset 'local/ant/medium-v0'"):
        common.config_algorithm("rorl", "local/ant/medium-v0")


def test_presets():
    args = run.parse_args(["--preset", "sizes", "--namespace", "bench", "--size", "100000"])
    assert args.datasets == [f"bench/hopper/medium-{n}-v0" for n in (20000, 40000, 60000, 80000)]
    args = run.parse_args(["--preset", "oos"])
    assert args.oos and args.datasets == ["local/hopper/medium-v0"] and args.configs[0] == "dasp-oos-a1-res"
    # the grids' DASP is the package's default: the same arguments as DASP's defaults under the preset
    algo, kwargs = common.config_algorithm(DASP_CONFIG, "local/hopper/medium-v0")
    variant = kwargs["policy_kwargs"]["dasp_forward_model"]
    assert algo is DASP and variant == DEFAULT_FORWARD_MODEL and kwargs["dasp_alpha"] == DASP_ALPHAS[variant]
    assert {**kwargs, "dasp_alpha": None, "policy_kwargs": {}} == {**preset("hopper-medium"), "policy_kwargs": {}}
    assert run.parse_args(["--preset", "alpha"]).configs == [f"dasp-a{a:g}-res" for a in ALPHA_STUDY]  # the default's
    assert run.parse_args(["--datasets", "local/hopper/medium-v0"]).configs == [DASP_CONFIG, *BASELINES]
    with pytest.raises(SystemExit):
        run.parse_args(["--datasets", "a", "--budget", "100", "--eval-freq", "30"])
    with pytest.raises(SystemExit):
        run.parse_args(["--datasets", "a", "--configs", "cql"])
    assert run.parse_args(["--datasets", "local/hopper/medium-v0"]).threads == 1
    assert run.parse_args(["--datasets", "local/hopper/medium-v0", "--threads", "2"]).threads == 2
    with pytest.raises(SystemExit):
        run.parse_args(["--datasets", "local/hopper/medium-v0", "--threads", "0"])


def test_a_failed_cell_leaves_the_others_results(hopper_ids, tmp_path, monkeypatch, capsys):
    """The other cells run on and keep their results; the failure is raised at the end, naming its cell."""
    run_cell = grid.run_cell

    def failing_seed0(dataset_id, config, seed, settings):
        if seed == 0:
            raise ValueError("seed 0 breaks")
        return run_cell(dataset_id, config, seed, settings)

    monkeypatch.setattr(grid, "run_cell", failing_seed0)
    argv = ["--datasets", hopper_ids[0], "--configs", "sacn", "--seeds", "0", "1", "--workers", "1", *TINY]
    with pytest.raises(ValueError, match="seed 0 breaks") as failed:
        run.main([*argv, "--out", str(tmp_path)])
    assert f"cell {hopper_ids[0]} sacn 0 of {tmp_path} failed" in failed.value.__notes__
    assert [path.parent.name for path in _results(tmp_path)] == ["seed1"]
    assert f"failed {hopper_ids[0]} sacn 0: ValueError: seed 0 breaks" in capsys.readouterr().out


def test_bad_grid_arguments_are_refused_before_any_cell(hopper_ids, capsys):
    """Repeated cells, counts below their least value and an OOS start step past the episode limit are refused by
    the command line, not by every cell or after all the training."""
    cases = [
        (["--seeds", "0", "0"], "--seeds names 0 more than once"),
        (["--configs", "sacn", "rorl", "sacn"], "--configs names sacn more than once"),
        (["--budget", "0"], "--budget 0 must be at least 1"),
        (["--eval-freq", "0"], "--eval-freq 0 must be at least 1"),
        (["--eval-episodes", "0"], "--eval-episodes 0 must be at least 1"),
        (["--pretrain-steps", "-1"], "--pretrain-steps -1 must be at least 0"),
        (["--n-critics", "0"], "--n-critics 0 must be at least 1"),
        (["--oos", "--oos-episodes", "0"], "--oos-episodes 0 must be at least 1"),
        (["--oos", "--oos-start-step", "1000"], "--oos-start-step 1000 is not below test/hopper/random-v0's episode "
         "limit of 1000 steps"),
    ]  # fmt: skip
    for extra, message in cases:
        with pytest.raises(SystemExit):
            run.parse_args(["--datasets", hopper_ids[0], *extra])
        assert message in capsys.readouterr().err
    assert run.parse_args(["--datasets", hopper_ids[0], "--oos", "--oos-start-step", "999"]).oos_start_step == 999


@pytest.mark.skipif(importlib.util.find_spec("d3rlpy") is None, reason="d3rlpy (anchors extra) not installed")
def test_td3bc_anchor(hopper_ids, tmp_path):
    out = tmp_path / "out"
    argv = ["--datasets", hopper_ids[0], "--configs", "td3bc", "--seeds", "0", "--oos", "--oos-episodes", "1"]
    text = run.main([*argv, *TINY, "--out", str(out)])
    (result,) = _results(out)
    assert (result.parent / "last_model.d3").exists()
    assert "| test/hopper/random-v0 | td3bc | 1 |" in text
    with open(out / "evaluations.csv") as file:
        assert [row["step"] for row in csv.DictReader(file)] == ["20", "40"]


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray (ray extra) not installed")
def test_ray_local(hopper_ids, tmp_path):
    out = tmp_path / "out"
    argv = ["--datasets", hopper_ids[0], "--configs", "sacn", "--seeds", "0", "--ray", "local"]
    text = run.main([*argv, *TINY, "--out", str(out)])
    assert len(_results(out)) == 1
    assert "| test/hopper/random-v0 | sacn | 1 |" in text


def test_load_speed(hopper_ids, tmp_path, monkeypatch):
    out = tmp_path / "load.jsonl"
    monkeypatch.setattr(sys, "argv", ["load_speed", hopper_ids[0], "--out", str(out)])
    load_speed.main()  # a stored dataset
    argv = ["load_speed", "--synthetic", "200", "--episode-length", "20", "--compare-minari", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    load_speed.main()  # written first, into a temporary MINARI_DATASETS_PATH
    stored, synthetic = [json.loads(line) for line in out.read_text().splitlines()]
    assert stored["dataset"] == hopper_ids[0] and "minari_iterate_episodes_seconds" not in stored
    assert synthetic["transitions"] == 200 and synthetic["episodes"] == 10
    assert synthetic["memory_ratio"] < 1.3 and isinstance(synthetic["minari_iterate_episodes_seconds"], float)
    monkeypatch.setattr(sys, "argv", ["load_speed", "--synthetic", "10", "--episode-length", "20"])
    with pytest.raises(SystemExit):
        load_speed.main()


def test_differences_names_the_nested_keys_that_differ():
    found = {"config": "rorl-k2", "settings": {"budget": 40, "eval_episodes": 1}}
    now = {"config": "rorl-k2", "settings": {"budget": 40, "eval_episodes": 2}, "seed": 0}
    assert grid.differences(found, now) == {"seed": (None, 0), "settings.eval_episodes": (1, 2)}
    assert grid.differences(now, now) == {}


def test_k_fidelity_measures_without_training(hopper_ids, tmp_path, capsys):
    kwargs = dict(n_critics=2, num_samples=2, batch_size=32, seed=0, policy_kwargs=dict(net_arch=[32, 32]))
    model = RORL("MlpPolicy", dataset=hopper_ids[0], **kwargs)
    model.learn(20)
    model.save(tmp_path / "rorl.zip")
    before = th.cat([p.detach().flatten() for p in model.policy.parameters()]), model.log_ent_coef.detach().clone()

    # the same seeds give the same gradients: the batch and the perturbations are the measurement's own
    first, second = (k_fidelity.step_gradients(model, batch_seed=3, draw_seed=7) for _ in range(2))
    assert first[0] == second[0] and all(th.equal(first[1][name], second[1][name]) for name in k_fidelity.GRADIENTS)
    assert set(first[0]) == {"policy", "policy_smooth", "td", "q_smooth", "ood"}
    # the perturbed terms' gradient, by hand: the whole gradient minus SAC-N's terms'
    _, other_draw = k_fidelity.step_gradients(model, batch_seed=3, draw_seed=8)
    assert not th.equal(other_draw["critic_perturbed"], first[1]["critic_perturbed"])
    assert th.allclose(
        other_draw["critic"] - other_draw["critic_perturbed"],
        first[1]["critic"] - first[1]["critic_perturbed"],
        atol=1e-5,
    )
    after = th.cat([p.detach().flatten() for p in model.policy.parameters()]), model.log_ent_coef.detach()
    assert th.equal(before[0], after[0]) and th.equal(before[1], after[1])  # nothing was trained

    argv = ["--model", str(tmp_path / "rorl.zip"), "--dataset", hopper_ids[0], "--ks", "1", "2", "4"]
    report = k_fidelity.main([*argv, "--batches", "2"])
    assert report["reference"] == 4 and set(report["results"]) == {"1", "2", "4"}
    for row in report["results"].values():
        assert all(abs(row[f"cos_{name}"]) <= 1 + 1e-6 and row[f"norm_{name}"] > 0 for name in k_fidelity.GRADIENTS)
        assert 0 < row["share_critic"] < 1 and 0 < row["share_actor"] < 1
    floor = report["results"]["4"]
    assert floor["cos_critic_perturbed"] < 1  # another draw of the perturbations: the noise floor
    # the max over more perturbations is at least as large, on average over the same batches
    assert report["results"]["1"]["terms"]["q_smooth"] <= floor["terms"]["q_smooth"]
    assert "| 4 (noise floor) |" in (tmp_path / "k_fidelity.md").read_text()
    with pytest.raises(SystemExit, match="overwrite"):
        k_fidelity.main(argv)
    with pytest.raises(SystemExit):
        k_fidelity.main([*argv, "--reference", "3", "--overwrite"])
    SACN("MlpPolicy", dataset=hopper_ids[0], n_critics=2, seed=0).save(tmp_path / "sacn.zip")
    with pytest.raises(SystemExit):
        k_fidelity.main(
            ["--model", str(tmp_path / "sacn.zip"), "--dataset", hopper_ids[0], "--out", str(tmp_path / "x.json")]
        )
    assert "was saved by 'SACN': give a RORL or DASP model" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()
    with pytest.raises(SystemExit):  # measured on the data it was trained on only
        k_fidelity.main([*argv[:3], hopper_ids[1], "--out", str(tmp_path / "other.json")])
    assert f"was trained on {hopper_ids[0]}, not --dataset {hopper_ids[1]}" in capsys.readouterr().err


def test_data_digest(hopper_ids, tmp_path):
    out = tmp_path / "digest.jsonl"
    first = data_digest.main([hopper_ids[0], "--out", str(out)])
    assert first["transitions"] == 300 and len(first["sha256"]) == 64
    assert data_digest.main([hopper_ids[0], "--expect", first["sha256"], "--out", str(out)]) == first  # repeatable
    assert data_digest.main([hopper_ids[1], "--out", str(out)])["sha256"] != first["sha256"]  # other data
    assert [json.loads(line)["sha256"] for line in out.read_text().splitlines()][:2] == [first["sha256"]] * 2
    with pytest.raises(SystemExit, match="not the expected 00: other data"):
        data_digest.main([hopper_ids[0], "--expect", "00", "--out", str(out)])
