import os
import warnings

import gymnasium as gym
import minari
import numpy as np
import pytest
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor

import sb3_dasp.datasets.loading as evaluation_loading
import sb3_dasp.evaluation as evaluation
from sb3_dasp import SACN
from sb3_dasp.datasets import DatasetNotFoundError
from sb3_dasp.evaluation import NormalizedEvalCallback, evaluate_normalized, normalized_score, reference_scores
from tests.helpers import tiny_sac

REF_MIN, REF_MAX = -1500.0, -100.0
EPISODE_STEPS = 5


def pendulum(max_episode_steps: int = EPISODE_STEPS) -> gym.Env:
    return gym.make("Pendulum-v1", max_episode_steps=max_episode_steps)


def collect(dataset_id: str, **kwargs) -> minari.MinariDataset:
    env = minari.DataCollector(pendulum())
    env.reset(seed=0)
    for _ in range(2):
        terminated = truncated = False
        while not (terminated or truncated):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        env.reset()
    return env.create_dataset(
        dataset_id=dataset_id,
        eval_env="Pendulum-v1",
        algorithm_name="random",
        author="sb3-dasp tests",
        author_email="tests@example.com",
        description="Two random Pendulum-v1 episodes.",
        code_permalink="https://example.com/sb3-dasp/tests",
        **kwargs,
    )


@pytest.fixture
def datasets(tmp_path, monkeypatch):
    """Two tiny local Minari datasets, with and without reference scores."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    with_refs = collect("test/pendulum/refs-v0", ref_min_score=REF_MIN, ref_max_score=REF_MAX)
    without_refs = collect("test/pendulum/norefs-v0")
    return with_refs, without_refs


class ConstantModel:
    """The SB3 ``predict`` interface with a constant action."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return np.full((len(observation), 1), 0.5, np.float32), state


def test_normalized_score_matches_minari(datasets):
    dataset = datasets[0]
    returns = np.array([-1500.0, -800.0, -100.0, 0.0])
    expected = 100 * minari.get_normalized_score(dataset, returns)
    np.testing.assert_allclose(expected, [0.0, 50.0, 100.0, 100 * 1500 / 1400])
    np.testing.assert_allclose(normalized_score(returns, dataset), expected)
    np.testing.assert_allclose(normalized_score(returns, "test/pendulum/refs-v0"), expected)
    np.testing.assert_allclose(normalized_score(returns, ref_min_score=REF_MIN, ref_max_score=REF_MAX), expected)
    assert normalized_score(-800.0, dataset).shape == ()
    assert normalized_score([-800.0], ref_min_score=REF_MIN, ref_max_score=REF_MAX).shape == (1,)
    assert reference_scores(dataset) == (REF_MIN, REF_MAX)
    assert reference_scores() is None


def test_missing_reference_scores_error_names_dataset_and_fix(datasets):
    with pytest.raises(ValueError, match=r"'test/pendulum/norefs-v0' has no reference scores.*ref_min_score="):
        normalized_score(-800.0, datasets[1])
    with pytest.raises(ValueError, match="needs a dataset with reference scores"):
        normalized_score(-800.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"ref_min_score": 0.0}, "ref_min_score=0.0 and ref_max_score=None: give both, or neither"),
        ({"ref_max_score": 1.0}, "ref_min_score=None and ref_max_score=1.0: give both, or neither"),
        ({"ref_min_score": 1.0, "ref_max_score": 1.0}, "the random policy's return .* must be below the expert's"),
        ({"ref_min_score": 3234.3, "ref_max_score": -20.27}, "ref_min_score=3234.3 and ref_max_score=-20.27: the"),
        ({"ref_min_score": float("nan"), "ref_max_score": 1.0}, "must be finite numbers"),
        ({"ref_min_score": "low", "ref_max_score": 1.0}, "must be finite numbers"),
    ],
)
def test_bad_reference_scores(kwargs, match):
    with pytest.raises(ValueError, match=match):
        normalized_score(0.0, **kwargs)


def test_dataset_and_reference_scores_are_exclusive(datasets):
    with pytest.raises(ValueError, match=f"dataset={datasets[0].id!r} and ref_min_score={REF_MIN!r} / .*not both"):
        reference_scores(datasets[0], REF_MIN, REF_MAX)


def test_evaluate_normalized_refuses_zero_episodes_and_flags_that_are_no_bools():
    with pytest.raises(ValueError, match="n_eval_episodes=0 must be an integer >= 1"):
        evaluate_normalized(ConstantModel(), pendulum(), n_eval_episodes=0)
    for name in ("deterministic", "warn"):
        with pytest.raises(ValueError, match=f"{name}='no' must be True or False"):
            evaluate_normalized(ConstantModel(), pendulum(), **{name: "no"})


def test_evaluate_normalized(datasets):
    env = Monitor(pendulum())
    env.reset(seed=0)
    result = evaluate_normalized(ConstantModel(), env, datasets[0], n_eval_episodes=3, deterministic=False)
    assert result["returns"].shape == result["normalized_scores"].shape == (3,)
    np.testing.assert_array_equal(result["episode_lengths"], [EPISODE_STEPS] * 3)
    np.testing.assert_allclose(result["normalized_scores"], normalized_score(result["returns"], datasets[0]))
    np.testing.assert_allclose(result["mean_return"], result["returns"].mean())
    np.testing.assert_allclose(result["std_return"], result["returns"].std())
    np.testing.assert_allclose(result["mean_normalized_score"], normalized_score(result["mean_return"], datasets[0]))
    np.testing.assert_allclose(result["std_normalized_score"], 100 * result["std_return"] / (REF_MAX - REF_MIN))


def test_evaluate_normalized_passes_deterministic_on():
    seen = []

    class FlagModel(ConstantModel):
        def predict(self, observation, state=None, episode_start=None, deterministic=False):
            seen.append(deterministic)
            return super().predict(observation, state, episode_start, deterministic)

    for deterministic in (True, False):
        evaluate_normalized(FlagModel(), Monitor(pendulum()), n_eval_episodes=1, deterministic=deterministic)
    assert set(seen[:EPISODE_STEPS]) == {True} and set(seen[EPISODE_STEPS:]) == {False}


def test_evaluate_normalized_without_references_and_warn():
    with pytest.warns(UserWarning, match="Monitor"):
        result = evaluate_normalized(ConstantModel(), pendulum(), n_eval_episodes=1, warn=True)
    assert result["normalized_scores"] is None and result["mean_normalized_score"] is None
    assert result["std_normalized_score"] is None and result["returns"].shape == (1,)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warn=False: no Monitor warning, even without Monitor
        refs = dict(ref_min_score=REF_MIN, ref_max_score=REF_MAX)
        result = evaluate_normalized(ConstantModel(), pendulum(), **refs, warn=False)
    assert result["normalized_scores"].shape == (10,)
    np.testing.assert_allclose(result["normalized_scores"], normalized_score(result["returns"], None, REF_MIN, REF_MAX))


def test_callback_saves_last_and_best_and_logs_normalized_score(datasets, tmp_path):
    model = tiny_sac()
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    callback = NormalizedEvalCallback(
        Monitor(pendulum()),
        dataset="test/pendulum/refs-v0",
        n_eval_episodes=2,
        eval_freq=2,
        log_path=str(tmp_path / "eval"),
        best_model_save_path=str(tmp_path / "models"),
        verbose=0,
    )
    model.learn(total_timesteps=4, callback=callback)
    assert os.path.isfile(tmp_path / "models" / "best_model.zip")
    assert os.path.isfile(tmp_path / "models" / "last_model.zip")
    SAC.load(tmp_path / "models" / "last_model.zip")
    evaluations = np.load(tmp_path / "eval" / "evaluations.npz")
    np.testing.assert_array_equal(evaluations["timesteps"], [2, 4])
    assert evaluations["results"].shape == evaluations["normalized_results"].shape == (2, 2)
    np.testing.assert_allclose(
        evaluations["normalized_results"],
        normalized_score(evaluations["results"], ref_min_score=REF_MIN, ref_max_score=REF_MAX),
    )
    progress = np.genfromtxt(tmp_path / "log" / "progress.csv", delimiter=",", names=True)
    logged = progress["evalnormalized_score"][~np.isnan(progress["evalnormalized_score"])]
    np.testing.assert_allclose(logged, evaluations["normalized_results"].mean(axis=1))
    assert callback.last_normalized_score == pytest.approx(logged[-1])
    logged_std = progress["evalnormalized_score_std"][~np.isnan(progress["evalnormalized_score_std"])]
    np.testing.assert_allclose(logged_std, evaluations["normalized_results"].std(axis=1))


def test_callback_best_by_mean_reward_last_at_every_eval(tmp_path, monkeypatch, capsys):
    scripted, passed = iter([[-5.0], [-1.0], [-3.0]]), []

    def scripted_evaluation(*args, **kwargs):
        passed.append(kwargs)
        return next(scripted), [EPISODE_STEPS]

    monkeypatch.setattr(evaluation, "evaluate_policy", scripted_evaluation)
    model = tiny_sac()
    model.set_logger(configure(None, []))
    saved = []
    atomic_save = evaluation.atomic_save

    def record(path, writer, **kwargs):  # the checkpoints go through the atomic writer, by their final names
        saved.append(os.path.basename(path))
        return atomic_save(path, writer, **kwargs)

    monkeypatch.setattr(evaluation, "atomic_save", record)
    monkeypatch.setattr(model, "save", lambda file: file.write(b"model"))
    new_best, after_eval = [], []
    callback = NormalizedEvalCallback(
        pendulum(),
        ref_min_score=-11.0,
        ref_max_score=-1.0,
        eval_freq=1,
        best_model_save_path=str(tmp_path),
        callback_on_new_best=_Recorder(new_best),
        callback_after_eval=_Recorder(after_eval),
        verbose=1,
        render=True,
        deterministic=False,
        warn=False,
    )
    callback.init_callback(model)
    for _ in range(3):
        assert callback.on_step()
    out = capsys.readouterr().out
    assert len(after_eval) == 3 and out.count("New best mean reward!") == 2
    assert out.count("Eval num_timesteps=") == 3 and "Normalized score: 80.00 +/- 0.00" in out  # -3 on -11..-1
    assert all((p["render"], p["deterministic"], p["warn"]) == (True, False, False) for p in passed)
    assert saved == ["last_model.zip", "best_model.zip", "last_model.zip", "best_model.zip", "last_model.zip"]
    assert sorted(os.listdir(tmp_path)) == ["best_model.zip", "last_model.zip"]  # no temporary file left
    assert len(new_best) == 2 and callback.best_mean_reward == -1.0 and callback.last_mean_reward == -3.0
    assert callback.last_normalized_score == pytest.approx(80.0)


def test_seeded_evaluations_and_a_continued_run(datasets, tmp_path):
    model = tiny_sac()
    model.set_logger(configure(None, []))

    def evaluate_at(callback: NormalizedEvalCallback, steps: list[int]) -> None:
        callback.init_callback(model)
        for step in steps:
            model.num_timesteps = step
            assert callback.on_step()

    def seeded(folder: str) -> NormalizedEvalCallback:
        env = Monitor(pendulum())
        kwargs = dict(n_eval_episodes=2, eval_freq=1, log_path=str(tmp_path / folder), verbose=0, eval_seed=7)
        return NormalizedEvalCallback(env, dataset="test/pendulum/refs-v0", **kwargs)

    left_alone = seeded("a")
    evaluate_at(left_alone, [2, 4, 6])
    continued = seeded("b")  # a fresh env, and the first run's file taken up to step 4 (its step-6 entry dropped)
    with pytest.raises(ValueError, match="until=-1 must be an integer >= 0"):
        continued.load_evaluations(str(tmp_path / "a" / "evaluations.npz"), until=-1)
    np.savez(tmp_path / "other.npz", timesteps=np.arange(3))
    with pytest.raises(ValueError, match="other.npz holds no results, ep_lengths: give the evaluations.npz"):
        continued.load_evaluations(str(tmp_path / "other.npz"), until=4)
    continued.load_evaluations(str(tmp_path / "a" / "evaluations.npz"), until=4)
    assert continued.evaluations_timesteps == [2, 4] and len(continued.evaluations_normalized) == 2
    evaluate_at(continued, [6])
    expected, found = np.load(tmp_path / "a" / "evaluations.npz"), np.load(tmp_path / "b" / "evaluations.npz")
    assert expected.files == found.files
    for key in expected.files:
        np.testing.assert_array_equal(expected[key], found[key])
    assert continued.best_mean_reward == left_alone.best_mean_reward
    every_row = seeded("c")  # by default up to the last evaluation, the step of the last_model.zip saved there
    every_row.load_evaluations(str(tmp_path / "a" / "evaluations.npz"))
    assert every_row.evaluations_timesteps == [2, 4, 6] and every_row._continued_from == 6
    assert continued.last_normalized_score == left_alone.last_normalized_score
    # unseeded, the env's streams go on: the same policy scores otherwise at its next evaluation
    kwargs = dict(n_eval_episodes=2, eval_freq=1, log_path=str(tmp_path / "c"), verbose=0)
    unseeded = NormalizedEvalCallback(Monitor(pendulum()), dataset=datasets[0], **kwargs)
    unseeded.eval_env.seed(7 + 2)
    evaluate_at(unseeded, [2, 4])
    assert unseeded.evaluations_results[0] == expected["results"][0].tolist()
    assert unseeded.evaluations_results[1] != expected["results"][1].tolist()


def test_continuing_fills_the_normalised_scores_refuses_uneven_rows_and_warns_of_a_dropped_best_model(tmp_path):
    model = tiny_sac()
    model.set_logger(configure(None, []))
    returns = [[-400.0, -500.0], [-300.0, -200.0], [-150.0, -100.0]]
    np.savez(tmp_path / "plain.npz", timesteps=[2, 4, 6], results=returns, ep_lengths=np.full((3, 2), 5))
    kwargs = dict(ref_min_score=REF_MIN, ref_max_score=REF_MAX, n_eval_episodes=1, eval_freq=1, verbose=0)
    continued = NormalizedEvalCallback(Monitor(pendulum()), log_path=str(tmp_path / "run"), **kwargs)
    continued.load_evaluations(str(tmp_path / "plain.npz"), until=4)  # written without reference scores
    expected = [normalized_score(row, None, REF_MIN, REF_MAX).tolist() for row in returns[:2]]
    assert continued.evaluations_normalized == expected and continued.last_normalized_score == np.mean(expected[1])
    np.savez(tmp_path / "uneven.npz", timesteps=[2, 4, 6], results=returns, ep_lengths=np.full((3, 2), 5),
             successes=[[True, False]])  # fmt: skip
    with pytest.raises(ValueError, match=r"uneven.npz: successes has not one row per evaluation \(3\)"):
        continued.load_evaluations(str(tmp_path / "uneven.npz"), until=4)
    # a file with normalised scores, continued without reference scores, would lose them at its next write
    np.savez(tmp_path / "scored.npz", timesteps=[2], results=returns[:1], ep_lengths=np.full((1, 2), 5),
             normalized_results=expected[:1])  # fmt: skip
    unscored = NormalizedEvalCallback(Monitor(pendulum()), n_eval_episodes=1, eval_freq=1, verbose=0)
    with pytest.raises(ValueError, match=r"scored.npz holds normalised scores, .* pass dataset= or ref_min_score="):
        unscored.load_evaluations(str(tmp_path / "scored.npz"), until=4)
    model.num_timesteps = 6  # the stopped run saved its best model at step 6, an evaluation that is dropped
    (tmp_path / "best").mkdir()
    model.save(tmp_path / "best" / "best_model.zip")
    with_best = NormalizedEvalCallback(Monitor(pendulum()), best_model_save_path=str(tmp_path / "best"), **kwargs)
    with pytest.warns(UserWarning, match=r"best_model.zip is the model of step 6, whose evaluation is dropped"):
        with_best.load_evaluations(str(tmp_path / "plain.npz"), until=4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with_best.load_evaluations(str(tmp_path / "plain.npz"), until=6)  # its evaluation kept: nothing to say


def test_callback_without_references_logs_returns_only(tmp_path):
    model = tiny_sac()
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    callback = NormalizedEvalCallback(
        Monitor(pendulum()), n_eval_episodes=1, eval_freq=1, log_path=str(tmp_path), verbose=0, warn=False
    )
    model.learn(total_timesteps=2, callback=callback)
    evaluations = np.load(tmp_path / "evaluations.npz")
    assert "normalized_results" not in evaluations and evaluations["results"].shape == (2, 1)
    with open(tmp_path / "log" / "progress.csv") as file:
        header = file.readline()
    assert "eval/mean_reward" in header and "normalized" not in header


def test_callback_missing_reference_scores_fails_early(datasets):
    with pytest.raises(ValueError, match="norefs-v0"):
        NormalizedEvalCallback(pendulum(), dataset=datasets[1])


class _Recorder(evaluation.BaseCallback):
    def __init__(self, calls: list):
        super().__init__()
        self.calls = calls

    def _on_step(self) -> bool:
        self.calls.append(self.n_calls)
        return True


def test_callback_refuses_an_earlier_runs_files_and_bad_counts(datasets, tmp_path):
    def callback(**kwargs) -> NormalizedEvalCallback:
        folders = dict(log_path=str(tmp_path / "run"), best_model_save_path=str(tmp_path / "run"))
        return NormalizedEvalCallback(
            Monitor(pendulum()), n_eval_episodes=1, eval_freq=2, verbose=0, **folders, **kwargs
        )

    model, first = tiny_sac(), callback()
    model.learn(2, callback=first)
    assert sorted(os.listdir(tmp_path / "run")) == ["best_model.zip", "evaluations.npz", "last_model.zip"]
    model.learn(2, callback=first, reset_num_timesteps=False)  # the callback's own files: it goes on with them
    assert np.load(tmp_path / "run" / "evaluations.npz")["timesteps"].tolist() == [2, 4]
    with pytest.raises(FileExistsError, match=r"evaluations.npz, .*best_model.zip, .*last_model.zip hold an earlier"):
        tiny_sac().learn(2, callback=callback())
    tiny_sac().learn(2, callback=callback(overwrite=True))
    second = tiny_sac()
    second.learn(2, callback=callback(overwrite=True))
    continued = callback()
    continued.load_evaluations(str(tmp_path / "run" / "evaluations.npz"), until=2)
    with pytest.raises(ValueError, match=r"The model starts at step 0, before the evaluations this callback goes on"):
        tiny_sac().learn(2, callback=continued)  # its evaluations would repeat steps 2 and 4
    second.learn(2, callback=continued, reset_num_timesteps=False)  # takes the earlier run up: allowed
    assert np.load(tmp_path / "run" / "evaluations.npz")["timesteps"].tolist() == [2, 4]
    with pytest.raises(ValueError, match=r"The model starts at step 0, before .* \(up to step 4\)"):
        second.learn(2, callback=continued)  # the same callback, the count restarted
    refused = (
        (dict(n_eval_episodes=0), "n_eval_episodes=0"),
        (dict(eval_freq=0), "eval_freq=0"),
        (dict(eval_seed=1.5), "eval_seed=1.5 must be an integer >= 0"),  # at construction, not after eval_freq steps
        (dict(overwrite="False"), "overwrite='False' must be True or False"),
        (dict(deterministic="False"), "deterministic='False' must be True or False"),
        (dict(render=1), "render=1 must be True or False"),
        (dict(warn=None), "warn=None must be True or False"),
        (dict(verbose=-1), "verbose=-1 must be an integer >= 0"),
    )
    for kwargs, match in refused:
        with pytest.raises(ValueError, match=match):
            NormalizedEvalCallback(pendulum(), **kwargs)


def test_a_continued_offline_run_evaluates_at_the_steps_of_the_run_left_alone(hopper_dataset, tmp_path):
    """Offline, one call is one gradient step: a run continued from a step that is not a multiple of eval_freq
    evaluates at the multiples, as the run left alone does."""

    def callback(folder: str, **kwargs) -> NormalizedEvalCallback:
        env = Monitor(gym.make("Hopper-v5"))
        return NormalizedEvalCallback(env, n_eval_episodes=1, eval_freq=2, log_path=str(tmp_path / folder), verbose=0,
                                      **kwargs)  # fmt: skip

    small = dict(n_critics=2, batch_size=16, policy_kwargs=dict(net_arch=[16]), seed=0)
    SACN("MlpPolicy", dataset=hopper_dataset, **small).learn(8, callback=callback("alone"))
    stopped = SACN("MlpPolicy", dataset=hopper_dataset, **small)
    stopped.learn(3, callback=callback("stopped"))
    stopped.save(tmp_path / "at3")
    continued = callback("stopped")
    continued.load_evaluations(str(tmp_path / "stopped" / "evaluations.npz"), until=3)
    SACN.load(tmp_path / "at3", dataset=hopper_dataset).learn(5, callback=continued, reset_num_timesteps=False)
    expected = np.load(tmp_path / "alone" / "evaluations.npz")["timesteps"].tolist()
    assert expected == [2, 4, 6, 8]
    assert np.load(tmp_path / "stopped" / "evaluations.npz")["timesteps"].tolist() == expected


def test_a_refused_offline_learn_leaves_the_step_count(hopper_dataset, tmp_path):
    """The callback's start is checked before learn() resets the count: the retry its message suggests works."""
    model = SACN("MlpPolicy", dataset=hopper_dataset, n_critics=2, batch_size=16, policy_kwargs=dict(net_arch=[16]))
    callback = NormalizedEvalCallback(Monitor(gym.make("Hopper-v5")), n_eval_episodes=1, eval_freq=2,
                                      log_path=str(tmp_path), verbose=0)  # fmt: skip
    model.learn(4, callback=callback)
    with pytest.raises(ValueError, match=r"The model starts at step 0, before .* \(up to step 4\)"):
        model.learn(2, callback=callback)
    assert (model.num_timesteps, model._n_updates) == (4, 4)
    other = NormalizedEvalCallback(Monitor(gym.make("Hopper-v5")), n_eval_episodes=1, eval_freq=2,
                                   log_path=str(tmp_path), verbose=0)  # fmt: skip
    with pytest.raises(FileExistsError, match="hold an earlier run's evaluations"):
        model.learn(2, callback=other, reset_num_timesteps=False)
    assert model.num_timesteps == 4
    model.learn(2, callback=callback, reset_num_timesteps=False)
    assert np.load(tmp_path / "evaluations.npz")["timesteps"].tolist() == [2, 4, 6]


def test_evaluations_of_another_folder_are_copied_not_written_over_an_earlier_run(tmp_path):
    """load_evaluations of another run's file does not make this callback's folders its own: an earlier run's
    files there are refused as for a new run."""
    first = NormalizedEvalCallback(Monitor(pendulum()), n_eval_episodes=1, eval_freq=2, log_path=str(tmp_path / "a"),
                                   verbose=0)  # fmt: skip
    model = tiny_sac()
    model.learn(2, callback=first)
    other = NormalizedEvalCallback(Monitor(pendulum()), n_eval_episodes=1, eval_freq=2, log_path=str(tmp_path / "b"),
                                   verbose=0)  # fmt: skip
    tiny_sac().learn(2, callback=other)
    written = (tmp_path / "b" / "evaluations.npz").read_bytes()
    into_b = NormalizedEvalCallback(Monitor(pendulum()), n_eval_episodes=1, eval_freq=2, log_path=str(tmp_path / "b"),
                                    verbose=0)  # fmt: skip
    into_b.load_evaluations(str(tmp_path / "a" / "evaluations.npz"), until=2)
    with pytest.raises(FileExistsError, match=r"b/evaluations.npz hold an earlier run's evaluations"):
        model.learn(2, callback=into_b, reset_num_timesteps=False)
    assert (tmp_path / "b" / "evaluations.npz").read_bytes() == written
    into_c = NormalizedEvalCallback(Monitor(pendulum()), n_eval_episodes=1, eval_freq=2, log_path=str(tmp_path / "c"),
                                    verbose=0)  # fmt: skip
    into_c.load_evaluations(str(tmp_path / "a" / "evaluations.npz"), until=2)
    model.learn(2, callback=into_c, reset_num_timesteps=False)  # an empty folder: the copy goes on there
    assert np.load(tmp_path / "c" / "evaluations.npz")["timesteps"].tolist() == [2, 4]


def test_reference_scores_of_an_id_never_download(monkeypatch):
    def no_network(*args, **kwargs):
        raise AssertionError("reference scores must not download a dataset")

    monkeypatch.setattr(minari, "load_dataset", no_network)
    monkeypatch.setattr(evaluation_loading, "_remote_reachable", no_network)
    for call in (lambda: reference_scores("test/absent/data-v0"), lambda: normalized_score(1.0, "test/absent/data-v0")):
        with pytest.raises(DatasetNotFoundError, match=r"'test/absent/data-v0' is not stored locally.* ref_max_score="):
            call()
