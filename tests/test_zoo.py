"""Tests of the RL Zoo integration (``sb3_dasp.zoo`` and ``sb3_dasp/hyperparams/*.yml``): train, enjoy and optimize,
tiny."""

from __future__ import annotations

import argparse
import inspect
import os
import subprocess
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from unittest import mock

import gymnasium as gym
import numpy as np
import optuna
import pytest
import yaml
from optuna.trial import TrialState
from rl_zoo3.exp_manager import ExperimentManager

from sb3_dasp import ALGORITHMS, DASP
from sb3_dasp.common.settings import ONLINE_ONLY_KEYS
from sb3_dasp.presets import apply_preset, preset
from sb3_dasp.zoo import HYPERPARAMS_DIR, PRESET_ALGOS, SAMPLERS, OfflineExperimentManager, main, sampling_around
from tests.helpers import HOPPER_REFS, collect

#: The zoo configuration of each algorithm (dasp has a second one, for the perturbed benchmarks).
CONFIGS = {
    "sacn": ["sacn.yml"],
    "edac": ["edac.yml"],
    "rorl": ["rorl.yml"],
    "dasp": ["dasp.yml", "dasp_oos.yml"],
}
#: Keys the zoo consumes itself; every other key of a configuration goes to the algorithm's constructor.
ZOO_KEYS = {"n_timesteps", "n_envs", "normalize", "env_wrapper", "vec_env_wrapper", "frame_stack", "callback"}
STEPS = 100
#: Tiny settings for every algorithm (the RORL presets' K and ensemble made small).
TINY = ["batch_size:32", "n_critics:2", "policy_kwargs:dict(net_arch=[32,32])"]
TINY_OPTIMIZE = [*TINY[:1], "num_samples:2", "dasp_pretrain_steps:50", "policy_kwargs:dict(net_arch=[32,32])"]
TINY_ALGO = {"rorl": ["num_samples:2"], "dasp": ["num_samples:2", "dasp_pretrain_steps:50"]}


def train_args(algo: str, *args: object) -> list[object]:
    """The zoo's train command on the Hopper-v5 entry of the algorithm's configuration (the shipped one, which the
    wrapper reads without ``-conf``), made small."""
    return ["train", "--algo", algo, "--env", "Hopper-v5", "--seed", 0, *args]


def constructor_parameters(algo: type) -> set[str]:
    """The keyword arguments of an algorithm's constructor, its own and its bases' (passed on as ``**kwargs``)."""
    return {name for cls in algo.__mro__ if "__init__" in vars(cls) for name in inspect.signature(cls).parameters}


@contextmanager
def datasets_in(workdir: Path) -> Iterator[None]:
    """Look up datasets in ``workdir / "datasets"``, and restore ``sys.argv`` (which ``main`` sets) afterwards."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(workdir / "datasets"))
        patch.setattr(sys, "argv", ["zoo"])
        yield


def zoo(workdir: Path, *args: object) -> None:
    """Run ``python -m sb3_dasp.zoo ARGS`` in this process, with the datasets of ``workdir``."""
    with datasets_in(workdir):
        main([str(arg) for arg in args])


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with two tiny random Hopper-v5 datasets, with and without reference scores."""
    path = tmp_path_factory.mktemp("zoo")
    with datasets_in(path):
        collect("Hopper-v5", "test/hopper/refs-v0", n_steps=300, **HOPPER_REFS)
        collect("Hopper-v5", "test/hopper/norefs-v0", n_steps=300)
    return path


@pytest.fixture(scope="module", params=list(ALGORITHMS))
def trained(request: pytest.FixtureRequest, workdir: Path) -> tuple[str, Path]:
    """The algorithm and run folder of a zoo training on the dataset with reference scores."""
    algo = request.param
    zoo(workdir, *train_args(algo, "-f", workdir / "logs" / algo, "-n", STEPS, "--eval-freq", STEPS // 2,
        "--eval-episodes", 2, "-params", "dataset:'test/hopper/refs-v0'", *TINY, *TINY_ALGO.get(algo, [])))  # fmt: skip
    return algo, workdir / "logs" / algo / algo / "Hopper-v5_1"


@pytest.mark.parametrize(
    ("algo", "config"), [(algo, name) for algo, names in CONFIGS.items() for name in names], ids=lambda value: value
)
def test_configs_are_constructor_arguments(algo: str, config: str) -> None:
    hyperparams = yaml.safe_load((HYPERPARAMS_DIR / config).read_text())
    cls = ALGORITHMS[algo]
    parameters = constructor_parameters(cls)
    docs = "".join(base.__doc__ or "" for base in cls.__mro__)
    assert set(hyperparams) == {"Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"}
    for env_id, entry in hyperparams.items():
        assert ("preset" in entry) == (algo in PRESET_ALGOS)
        kwargs = {key: value for key, value in apply_preset(entry, algo).items() if key not in ZOO_KEYS}
        for key in kwargs:
            assert key in parameters and f":param {key}:" in docs, f"{env_id}: {key}"
        assert int(entry["n_timesteps"]) == 3_000_000
        assert kwargs["dataset"] == f"mujoco/{env_id.split('-')[0].lower()}/medium-v0"
        kwargs["dataset"] = None
        model = cls(env=gym.make(env_id), **kwargs)
        assert model.policy_kwargs.get("net_arch") is None and model.policy.net_arch == [256, 256, 256]


def test_train(trained: tuple[str, Path]) -> None:
    algo, run = trained
    assert (run / "Hopper-v5.zip").is_file()
    assert {"best_model.zip", "last_model.zip"} <= {path.name for path in run.iterdir()}
    config = yaml.unsafe_load((run / "Hopper-v5" / "config.yml").read_text())
    assert config["dataset"] == "test/hopper/refs-v0" and config["n_critics"] == 2
    evaluations = np.load(run / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [STEPS // 2, STEPS]  # eval_freq counts gradient steps
    normalized = (
        100
        * (evaluations["results"] - HOPPER_REFS["ref_min_score"])
        / (HOPPER_REFS["ref_max_score"] - HOPPER_REFS["ref_min_score"])
    )
    np.testing.assert_allclose(evaluations["normalized_results"], normalized)
    model = ALGORITHMS[algo].load(run / "Hopper-v5.zip")
    assert type(model) is ALGORITHMS[algo] and model.num_timesteps == STEPS and model.n_critics == 2
    if algo in PRESET_ALGOS:  # the preset's values, but where -params overrode them
        assert model.q_ood_uncertainty_reg == 2.0 and model.num_samples == 2
        # config.yml records every value trained with, beside the preset's name
        assert config["preset"] == "hopper-medium" and config["q_ood_uncertainty_reg"] == 2.0
        assert (
            config["num_samples"] == 2 and config["policy_smooth_eps"] == preset("hopper-medium")["policy_smooth_eps"]
        )
    if algo == "dasp":  # the package's default DASP model at its own weight, beside the preset
        assert model.policy.dasp_model.is_trained and model.policy.dasp_variant == "residual"
        assert model.dasp_alpha == 1.0 and model.dasp_critic_lambda == 10.0


def test_enjoy(workdir: Path, trained: tuple[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    algo, run = trained
    zoo(workdir, "enjoy", "--algo", algo, "--env", "Hopper-v5", "-f", workdir / "logs" / algo, "--no-render",
        "-n", 300)  # fmt: skip
    out = capsys.readouterr().out
    assert f"Loading {run / 'Hopper-v5.zip'}" in out
    n_episodes = out.count("Episode Reward:")
    assert n_episodes > 0 and f"{n_episodes} Episodes" in out


@pytest.mark.parametrize("trained", ["dasp"], indirect=True)
def test_record_video(workdir: Path, trained: tuple[str, Path]) -> None:
    # MuJoCo picks its OpenGL backend when it is imported, so headless rendering (EGL) needs a process of its own
    env = {**os.environ, "MUJOCO_GL": "egl", "MINARI_DATASETS_PATH": str(workdir / "datasets")}
    probe = "import gymnasium as gym; e = gym.make('Hopper-v5', render_mode='rgb_array'); e.reset(); e.render()"
    if subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True).returncode:
        pytest.skip("MuJoCo cannot render headless here (no EGL)")
    algo, run = trained
    videos = workdir / "videos"
    command = [sys.executable, "-m", "sb3_dasp.zoo", "record_video", "--algo", algo, "--env", "Hopper-v5",
               "-f", str(workdir / "logs" / algo), "-n", "20", "-o", str(videos)]  # fmt: skip
    result = subprocess.run(command, env=env, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert f"Loading {run / 'Hopper-v5.zip'}" in result.stdout
    assert [path.stat().st_size > 0 for path in videos.glob("*.mp4")] == [True]


def test_optimize_and_train_a_trial(workdir: Path) -> None:
    storage, logs = workdir / "study.log", workdir / "optimize"
    study_args = ["--storage", storage, "--study-name", "dasp-test"]
    zoo(workdir, *train_args("dasp", "-f", logs, "-optimize", *study_args, "--n-trials", 2, "-n", STEPS // 2,
        "--n-evaluations", 1, "--eval-episodes", 2, "--no-optim-plots",
        "-params", "dataset:'test/hopper/refs-v0'", *TINY_OPTIMIZE))  # fmt: skip
    backend = optuna.storages.journal.JournalFileBackend(str(storage))
    study = optuna.load_study(study_name="dasp-test", storage=optuna.storages.JournalStorage(backend))
    assert [trial.state for trial in study.trials] == [TrialState.COMPLETE] * 2
    assert set(study.trials[1].params) == {
        "learning_rate", "n_critics", "policy_smooth_reg", "q_ood_reg", "dasp_alpha", "dasp_tau"
    }  # fmt: skip
    assert list((logs / "dasp").glob("report_Hopper-v5_2-trials-*.csv"))

    # --trial-id trains with a trial's parameters (through HYPERPARAMS_CONVERTER); here on a dataset without
    # reference scores, so the evaluations hold returns only
    zoo(workdir, *train_args("dasp", "-f", logs, *study_args, "--trial-id", 1, "-n", STEPS // 2,
        "--eval-freq", STEPS // 2, "--eval-episodes", 1,
        "-params", "dataset:'test/hopper/norefs-v0'", *TINY_OPTIMIZE))  # fmt: skip
    run = logs / "dasp" / "Hopper-v5_2"
    config = yaml.unsafe_load((run / "Hopper-v5" / "config.yml").read_text())
    assert {key: config[key] for key in study.trials[1].params} == study.trials[1].params
    model = DASP.load(run / "Hopper-v5.zip")
    assert model.dasp_alpha == study.trials[1].params["dasp_alpha"]
    assert model.n_critics == study.trials[1].params["n_critics"]
    assert "normalized_results" not in np.load(run / "evaluations.npz")


def manager(tmp_path: Path, algo: str = "dasp", **kwargs: object) -> OfflineExperimentManager:
    """The experiment manager of ``train --algo ALGO --env Hopper-v5`` (hyperparameters passed to its hooks)."""
    return OfflineExperimentManager(argparse.Namespace(), algo, "Hopper-v5", str(tmp_path), **kwargs)


def test_the_shipped_configurations_are_found(tmp_path: Path) -> None:
    assert manager(tmp_path).config == str(HYPERPARAMS_DIR / "dasp.yml")  # without -conf
    assert manager(tmp_path, config="dasp_oos.yml").config == str(HYPERPARAMS_DIR / "dasp_oos.yml")
    own = tmp_path / "dasp_oos.yml"
    own.write_text("{}")
    assert manager(tmp_path, config=str(own)).config == str(own)  # a path that exists is the user's
    missing = str(tmp_path / "elsewhere" / "dasp.yml")
    assert manager(tmp_path, config=missing).config == missing  # a path is never replaced (the zoo reports it)
    assert manager(tmp_path, "sac").config.endswith("rl_zoo3/hyperparams/sac.yml")  # other algorithms: the zoo's


def test_save_replay_buffer_is_refused_before_training(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="--save-replay-buffer: DASP trains on its dataset"):
        manager(tmp_path, save_replay_buffer=True)


@pytest.mark.parametrize("algo", list(ALGORITHMS))
def test_every_sampler_gives_arguments_its_algorithm_takes(algo: str, tmp_path: Path) -> None:
    """-optimize runs only dasp's sampler in these tests; each one's samples build its algorithm."""
    with datasets_in(tmp_path):
        dataset = collect("Hopper-v5", "test/hopper/sampled-v0", n_steps=100)
        study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
        for _ in range(3):
            params = SAMPLERS[algo](study.ask(), 3, 1, {})
            model = ALGORITHMS[algo]("MlpPolicy", dataset=dataset, batch_size=16, **params)
            assert all(getattr(model, name) == value for name, value in params.items() if name != "learning_rate")


def test_samplers_leave_out_what_has_no_effect_in_the_configuration(tmp_path: Path) -> None:
    """No OOD weight where the uncertainty weight is 0 (halfcheetah), no tau with the authors' model (refused)."""
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    assert {"q_ood_reg", "dasp_tau"} <= set(SAMPLERS["dasp"](study.ask(), 3, 1, {}))
    halfcheetah = {**preset("halfcheetah-medium"), "policy_kwargs": {"dasp_model": "authors"}}
    with sampling_around(halfcheetah):
        params = SAMPLERS["dasp"](study.ask(), 3, 1, {})
        assert "q_ood_reg" not in SAMPLERS["rorl"](study.ask(), 3, 1, {})
    assert not {"q_ood_reg", "dasp_tau"} & set(params) and {"dasp_alpha", "policy_smooth_reg"} <= set(params)
    with datasets_in(tmp_path):  # the samples build the authors' model, which a numeric tau would not
        dataset = collect("Hopper-v5", "test/hopper/sampled-v0", n_steps=100)
        kwargs = {**halfcheetah, **params, "policy_kwargs": {"dasp_model": "authors", "dasp_hidden_dim": 8}}
        sampled = ALGORITHMS["dasp"]("MlpPolicy", dataset=dataset, batch_size=16, **kwargs)
        assert sampled.policy.dasp_model_kind == "authors"
    experiment = manager(tmp_path)  # the manager samples every trial around its configuration
    experiment._hyperparams = halfcheetah

    def zoo_objective(self: ExperimentManager, trial: optuna.Trial) -> float:  # the zoo's samples its trial first
        return float("dasp_tau" in SAMPLERS["dasp"](trial, 3, 1, {}))

    with mock.patch.object(ExperimentManager, "objective", zoo_objective):
        assert experiment.objective(study.ask()) == 0.0


def test_env_wrappers_are_warned_about(tmp_path: Path) -> None:
    hyperparams = {"dataset": "test/hopper/refs-v0", "n_timesteps": 10, "env_wrapper": "gymnasium.wrappers.ClipReward"}
    with pytest.warns(UserWarning, match=r"env_wrapper='gymnasium.wrappers.ClipReward': the zoo evaluates DASP"):
        manager(tmp_path)._preprocess_hyperparams(dict(hyperparams))


def test_the_callers_argv_is_given_back() -> None:
    before = list(sys.argv)
    with pytest.raises(SystemExit):
        main(["enjoy", "--help"])  # rl-zoo3 parses sys.argv, set for it
    assert sys.argv == before


def test_record_video_refuses_several_envs() -> None:
    with pytest.raises(SystemExit, match="record_video --n-envs 2: the package's models load with one environment"):
        main(["record_video", "--algo", "dasp", "--env", "Hopper-v5", "--n-envs", "2", "-n", "10"])


def test_online_only_keys_are_dropped(tmp_path: Path) -> None:
    sac_keys = {"buffer_size": 10**6, "learning_starts": 10_000, "train_freq": [1, "step"], "gradient_steps": 1,
                "noise_type": "normal", "noise_std": 0.1, "use_sde": True, "n_steps": 3}  # fmt: skip
    hyperparams = {"dataset": "test/hopper/refs-v0", "n_timesteps": 10, "n_envs": 4, **sac_keys}  # policy: the default
    experiment = manager(tmp_path)
    with pytest.warns(UserWarning, match="online-only"), pytest.warns(UserWarning, match="n_envs=4"):
        kwargs, *_ = experiment._preprocess_hyperparams(hyperparams)
    assert kwargs == {"dataset": "test/hopper/refs-v0", "policy": "MlpPolicy"}
    assert experiment.n_envs == 1 and experiment.n_timesteps == 10 and set(sac_keys) <= set(ONLINE_ONLY_KEYS)


@pytest.mark.parametrize(
    ("hyperparams", "match"),
    [({"dataset": "test/hopper/refs-v0", "n_timesteps": 10, "normalize": True}, "normalize_observations"),
     ({"dataset": "test/hopper/refs-v0", "n_timesteps": 10, "frame_stack": 4}, "frame_stack=4: the dataset's"),
     ({"dataset": "test/hopper/refs-v0", "n_timesteps": 10, "callback": "rl_zoo3.callbacks.ParallelTrainCallback"},
      "ParallelTrainCallback: DASP makes its gradient steps itself"),
     ({"n_timesteps": 10}, "name no dataset")],
)  # fmt: skip
def test_refused_hyperparams(tmp_path: Path, hyperparams: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        manager(tmp_path)._preprocess_hyperparams(hyperparams)


def test_download_key_reaches_the_model_and_the_callback(tmp_path: Path) -> None:
    experiment = manager(tmp_path)
    assert experiment.download  # the default: a dataset id not stored locally is downloaded
    kwargs, *_ = experiment._preprocess_hyperparams({"dataset": "test/hopper/refs-v0", "n_timesteps": 10,
                                                     "download": False})  # fmt: skip
    assert kwargs["download"] is False and experiment.download is False


def test_preset_key_is_expanded(tmp_path: Path) -> None:
    hyperparams = {"dataset": "test/hopper/refs-v0", "n_timesteps": 10, "preset": "walker2d-medium", "q_ood_reg": 0.3}
    kwargs, *_ = manager(tmp_path)._preprocess_hyperparams(dict(hyperparams))
    assert kwargs["n_critics"] == 7 and kwargs["dasp_alpha"] == 0.0 and kwargs["q_ood_reg"] == 0.3
    assert "preset" not in kwargs
    with pytest.raises(ValueError, match="preset='walker2d-medium': SACN has no presets"):
        manager(tmp_path, "sacn")._preprocess_hyperparams(dict(hyperparams))
    with pytest.raises(ValueError, match="hopper-mediun"):
        manager(tmp_path)._preprocess_hyperparams({**hyperparams, "preset": "hopper-mediun"})
    # -params that change the preset alone keep the YAML file's dataset: named, it is another preset's
    other = {"dataset": "mujoco/hopper/medium-v0", "n_timesteps": 10, "preset": "hopper-medium-replay"}
    match = "preset='hopper-medium-replay' holds the settings of local/hopper/medium-replay-v0, but the run trains on"
    with pytest.warns(UserWarning, match=match):
        manager(tmp_path)._preprocess_hyperparams(dict(other))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        manager(tmp_path)._preprocess_hyperparams({**other, "dataset": "bench/hopper/medium-replay-v1"})


@pytest.mark.parametrize("budget", ["0", "-5"])
def test_nonpositive_budget_refused(budget: str) -> None:
    """In every spelling the zoo's parser takes: -n N, -nN, --n-timesteps=N, an abbreviation."""
    for spelling in (["-n", budget], [f"-n{budget}"], [f"--n-timesteps={budget}"], ["--n-time", budget]):
        with pytest.raises(SystemExit, match=f"-n {budget}: the number of gradient steps must be positive"):
            main(["train", "--algo", "sacn", "--env", "Hopper-v5", *spelling])
    with pytest.raises(SystemExit):  # not a number: the parser's own error
        main(["train", "--algo", "sacn", "--env", "Hopper-v5", "-n", "ten"])


def test_module_entry_point_registers_the_algorithms() -> None:
    command = [sys.executable, "-m", "sb3_dasp.zoo", "train", "--help"]
    result = subprocess.run(command, capture_output=True, text=True, check=True)
    choices = result.stdout.replace("\n", "").replace(" ", "")
    assert all(f",{algo}" in choices for algo in ALGORITHMS) and "--study-name" in result.stdout
    with pytest.raises(SystemExit, match=r"usage: python -m sb3_dasp.zoo \{train,enjoy,record_video\}"):
        main(["plot"])
