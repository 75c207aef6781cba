"""Evaluation on the D4RL normalised-score scale: 0 is a random policy, 100 an expert (the scale of paper tables).

Reference scores come from a Minari dataset's metadata (``ref_min_score`` / ``ref_max_score``, the keys
``minari.get_normalized_score`` reads) or are given directly. Say which reference a table uses: locally built v5
datasets may carry D4RL's (v2) references, which are close to, not identical with, v5 ones.
"""

import os
import warnings
from typing import Any, TypeAlias

import gymnasium as gym
import minari
import numpy as np
from minari import MinariDataset
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, sync_envs_normalization

from sb3_dasp.common.atomic import atomic_save
from sb3_dasp.common.offline_sac import OfflineSAC
from sb3_dasp.common.saving import read_saved_data
from sb3_dasp.common.validation import check_bool, check_number
from sb3_dasp.datasets import DatasetNotFoundError, resolve_dataset
from sb3_dasp.datasets.references import check_reference_scores

DatasetLike: TypeAlias = str | MinariDataset | None


def reference_scores(
    dataset: DatasetLike = None, ref_min_score: float | None = None, ref_max_score: float | None = None
) -> tuple[float, float] | None:
    """
    The (random, expert) reference returns of a dataset, or the ones given.

    :param dataset: Minari dataset, or the id of a locally stored one (it is not downloaded for two numbers),
        whose metadata holds ``ref_min_score`` and ``ref_max_score``; ``None`` to use the scores given.
    :param ref_min_score: Return of the random policy (score 0); give it with ``ref_max_score`` and no dataset.
    :param ref_max_score: Return of the expert policy (score 100); give it with ``ref_min_score`` and no dataset.
    :return: ``(ref_min_score, ref_max_score)``, or ``None`` when no dataset and no scores are given.
    """
    if (ref_min_score is None) != (ref_max_score is None):
        raise ValueError(f"ref_min_score={ref_min_score!r} and ref_max_score={ref_max_score!r}: give both, or neither.")
    if dataset is not None and ref_min_score is not None:
        raise ValueError(
            f"dataset={getattr(dataset, 'id', dataset)!r} and ref_min_score={ref_min_score!r} / "
            f"ref_max_score={ref_max_score!r}: give either a dataset or the scores, not both."
        )
    if dataset is not None:
        resolved = _local_dataset(dataset)
        ref_min_score = resolved.storage.metadata.get("ref_min_score")
        ref_max_score = resolved.storage.metadata.get("ref_max_score")
        if ref_min_score is None or ref_max_score is None:
            dataset_id = resolved.spec.dataset_id
            raise ValueError(
                f"Dataset {dataset_id!r} has no reference scores (ref_min_score/ref_max_score in its metadata). "
                "Pass ref_min_score= and ref_max_score= instead of the dataset, or rebuild it with "
                "minari.create_dataset(..., ref_min_score=..., ref_max_score=...)."
            )
    if ref_min_score is None or ref_max_score is None:
        return None
    check_reference_scores(ref_min_score, ref_max_score)
    return float(ref_min_score), float(ref_max_score)


def _local_dataset(dataset: str | MinariDataset) -> MinariDataset:
    """The dataset, never downloaded: an id that is not stored locally says how to give its references instead."""
    try:
        return resolve_dataset(dataset, download=False)
    except DatasetNotFoundError as error:
        raise DatasetNotFoundError(
            f"{error} To score without the data, pass its reference scores, ref_min_score= and ref_max_score=."
        ) from error


def normalized_score(
    returns: float | np.ndarray | list[float],
    dataset: DatasetLike = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
) -> np.ndarray:
    """
    Normalised score on the D4RL scale: ``100 * (return - ref_min_score) / (ref_max_score - ref_min_score)``.

    With a dataset, this is ``100 * minari.get_normalized_score(dataset, returns)``.

    :param returns: One undiscounted episode return, or several.
    :param dataset: Minari dataset, or the id of a locally stored one, holding the reference scores in its metadata.
    :param ref_min_score: Return of the random policy (score 0), when no dataset is given.
    :param ref_max_score: Return of the expert policy (score 100), when no dataset is given.
    :return: The normalised scores, same shape as ``returns``.
    """
    dataset = None if dataset is None else _local_dataset(dataset)
    references = reference_scores(dataset, ref_min_score, ref_max_score)
    if references is None:
        raise ValueError("normalized_score needs a dataset with reference scores, or ref_min_score and ref_max_score.")
    returns = np.asarray(returns, dtype=np.float64)
    if dataset is not None:
        return 100.0 * minari.get_normalized_score(dataset, returns)
    ref_min, ref_max = references
    return 100.0 * (returns - ref_min) / (ref_max - ref_min)


def evaluate_normalized(
    model: BaseAlgorithm,
    env: gym.Env | VecEnv,
    dataset: DatasetLike = None,
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    warn: bool = True,
) -> dict[str, Any]:
    """
    Evaluate a policy with SB3's ``evaluate_policy`` and report returns and normalised scores.

    :param model: Anything with SB3's ``predict`` (a trained algorithm or policy).
    :param env: The evaluation env (wrap it in ``Monitor`` to report the true episode returns).
    :param dataset: Minari dataset, or the id of a locally stored one, holding the reference scores; ``None`` with
        no ref scores reports returns only (the normalised entries are ``None``).
    :param n_eval_episodes: Number of episodes.
    :param deterministic: Whether to use deterministic actions.
    :param ref_min_score: Return of the random policy (score 0), when no dataset is given.
    :param ref_max_score: Return of the expert policy (score 100), when no dataset is given.
    :param warn: Passed to ``evaluate_policy`` (warns when ``env`` is not wrapped in ``Monitor``).
    :return: ``returns``, ``episode_lengths`` and ``normalized_scores`` (arrays), ``mean_return``, ``std_return``,
        ``mean_normalized_score`` and ``std_normalized_score`` (floats; normalised ones ``None`` without references).
    """
    check_number("n_eval_episodes", n_eval_episodes, 1, integer=True)
    check_bool("deterministic", deterministic)
    check_bool("warn", warn)
    references = reference_scores(dataset, ref_min_score, ref_max_score)
    episode_returns, lengths = evaluate_policy(
        model,
        env,
        n_eval_episodes=n_eval_episodes,
        deterministic=deterministic,
        return_episode_rewards=True,
        warn=warn,
    )
    returns = np.asarray(episode_returns, dtype=np.float64)
    scores = None if references is None else normalized_score(returns, None, *references)
    return {
        "returns": returns,
        "episode_lengths": np.asarray(lengths),
        "normalized_scores": scores,
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "mean_normalized_score": None if scores is None else float(np.mean(scores)),
        "std_normalized_score": None if scores is None else float(np.std(scores)),
    }


class NormalizedEvalCallback(EvalCallback):
    """
    SB3's ``EvalCallback`` that also reports the D4RL normalised score and keeps the last checkpoint.

    At each evaluation it logs ``eval/normalized_score`` and ``eval/normalized_score_std`` (when reference scores
    are known) next to EvalCallback's keys, saves ``last_model.zip`` in ``best_model_save_path``, and
    ``best_model.zip`` there by EvalCallback's rule (highest mean return so far). Tables report the last model;
    the best one, picked with online evaluations an offline method may not use, is shown separately, never instead.
    ``evaluations.npz`` (in ``log_path``) holds EvalCallback's arrays (``timesteps``, ``results``, ``ep_lengths``,
    ``successes``) and ``normalized_results`` (per-episode normalised scores; only with reference scores).
    The three files are written atomically (:func:`sb3_dasp.common.atomic.atomic_save`): a run killed or failing
    (disk full) while saving leaves the previous version of each file whole.

    With offline training (``DASP``), ``num_timesteps`` counts gradient steps and ``on_step`` is called once per
    gradient step, so ``eval_freq`` counts gradient steps, as ``timesteps`` in ``evaluations.npz`` do: the
    evaluations fall on the steps that are multiples of ``eval_freq``, also in a run continued from any step.
    A ``learn()`` that would start before the last evaluation kept (one that restarts the step count, say) is
    refused: its evaluations would repeat steps already in the file.

    :param eval_env: The environment used for evaluation.
    :param dataset: Minari dataset, or the id of a locally stored one, holding the reference scores; ``None`` with
        no ref scores logs returns only, like ``EvalCallback``.
    :param ref_min_score: Return of the random policy (score 0), when no dataset is given.
    :param ref_max_score: Return of the expert policy (score 100), when no dataset is given.
    :param callback_on_new_best: Callback to trigger when there is a new best model (by mean return).
    :param callback_after_eval: Callback to trigger after every evaluation.
    :param n_eval_episodes: The number of episodes to test the agent.
    :param eval_freq: Evaluate the agent every ``eval_freq`` calls of the callback.
    :param log_path: Folder where ``evaluations.npz`` is written, updated at each evaluation.
    :param best_model_save_path: Folder where ``best_model.zip`` and ``last_model.zip`` are saved.
    :param deterministic: Whether to use deterministic actions.
    :param render: Whether to render the environment during evaluation.
    :param verbose: 0 for no output, 1 for the evaluation results.
    :param warn: Passed to ``evaluate_policy`` (warns when ``eval_env`` is not wrapped in ``Monitor``).
    :param eval_seed: When set, ``eval_env`` is reseeded with ``eval_seed + num_timesteps`` before each
        evaluation, so that an evaluation's episodes depend on its step only (with deterministic actions: sampled
        ones also draw from torch's global stream): a run stopped and continued (:meth:`load_evaluations`)
        evaluates as the same run left alone. None: the env's streams go on from one
        evaluation to the next, as with ``EvalCallback``.
    :param overwrite: Replace the ``evaluations.npz``, ``best_model.zip`` and ``last_model.zip`` of an earlier run
        found in ``log_path`` or ``best_model_save_path`` (without it they are refused when training starts, unless
        :meth:`load_evaluations` took them up to continue that run).
    """

    def __init__(
        self,
        eval_env: gym.Env | VecEnv,
        dataset: DatasetLike = None,
        ref_min_score: float | None = None,
        ref_max_score: float | None = None,
        callback_on_new_best: BaseCallback | None = None,
        callback_after_eval: BaseCallback | None = None,
        n_eval_episodes: int = 5,
        eval_freq: int = 10000,
        log_path: str | None = None,
        best_model_save_path: str | None = None,
        deterministic: bool = True,
        render: bool = False,
        verbose: int = 1,
        warn: bool = True,
        eval_seed: int | None = None,
        overwrite: bool = False,
    ):
        check_number("n_eval_episodes", n_eval_episodes, 1, integer=True)
        check_number("eval_freq", eval_freq, 1, integer=True)
        if eval_seed is not None:  # checked now, not at the first evaluation after eval_freq steps of training
            check_number("eval_seed", eval_seed, 0, integer=True)
        check_number("verbose", verbose, 0, integer=True)
        for name, flag in (
            ("deterministic", deterministic),
            ("render", render),
            ("warn", warn),
            ("overwrite", overwrite),
        ):
            check_bool(name, flag)  # "False" would count as true
        super().__init__(
            eval_env,
            callback_on_new_best=callback_on_new_best,
            callback_after_eval=callback_after_eval,
            n_eval_episodes=n_eval_episodes,
            eval_freq=eval_freq,
            log_path=log_path,
            best_model_save_path=best_model_save_path,
            deterministic=deterministic,
            render=render,
            verbose=verbose,
            warn=warn,
        )
        self.references = reference_scores(dataset, ref_min_score, ref_max_score)
        self.eval_seed = eval_seed
        self.evaluations_normalized: list[list[float]] = []
        self.last_normalized_score = -np.inf
        self.overwrite = overwrite
        self._continues = False  # the folders hold this callback's run (load_evaluations, or a first learn)
        self._continued_from = 0  # the step load_evaluations continues from

    def _evaluations_file(self) -> str | None:
        """The ``evaluations.npz`` this callback writes (EvalCallback's ``log_path`` is ``<folder>/evaluations``)."""
        return None if self.log_path is None else f"{self.log_path}.npz"

    def _earlier_files(self) -> list[str]:
        """The files of an earlier run this callback would replace."""
        own = self._evaluations_file()
        files = [] if own is None else [own]
        if self.best_model_save_path is not None:
            files += [os.path.join(self.best_model_save_path, name) for name in ("best_model.zip", "last_model.zip")]
        return [file for file in files if os.path.exists(file)]

    def check_start(self, start: int) -> None:
        """Check that a run starting at gradient step ``start`` can write this callback's files: an offline
        model's ``learn()`` calls it before it resets its step count, so that a refused call leaves the model as it
        was.

        :param start: the model's step when the run starts (0 unless it continues with
            ``reset_num_timesteps=False``)
        :raises FileExistsError: when the folders hold an earlier run's files this callback would write over
        :raises ValueError: when the run would repeat the steps of evaluations this callback goes on from
        """
        earlier = [] if self.overwrite or self._continues else self._earlier_files()
        if earlier:
            raise FileExistsError(
                f"{', '.join(earlier)} hold an earlier run's evaluations or models: give this run other folders, "
                "pass overwrite=True to replace them, or call load_evaluations() to continue that run"
            )
        kept = max(self.evaluations_timesteps, default=0)
        if start < max(kept, self._continued_from):
            raise ValueError(
                f"The model starts at step {start}, before the evaluations this callback goes on from (up to step "
                f"{max(kept, self._continued_from)}): its evaluations would repeat their steps. Continue the model "
                "those evaluations are of with learn(..., reset_num_timesteps=False), or give this run a new callback"
            )

    def _init_callback(self) -> None:
        start = self.model.num_timesteps
        self.check_start(start)  # again, for models of other classes, whose learn() does not call it first
        super()._init_callback()
        if isinstance(self.model, OfflineSAC):  # one call per gradient step: evaluate at the multiples of eval_freq
            self.n_calls = start
        self._continues = True  # the files are this callback's own from now on: another learn() goes on with them

    def load_evaluations(self, path: str, until: int | None = None) -> None:
        """Take up the evaluations a stopped run wrote, so that ``evaluations.npz`` and the best model go on where
        it stopped: those of ``path`` up to step ``until`` (the step of the saved model that is continued; a later
        one, written before the run stopped, is dropped and made again).

        The normalised scores are computed from the returns when the file has none and this callback has
        reference scores, so that every row of ``evaluations.npz`` has one. ``best_model.zip`` stays as it is:
        when it is the model of a dropped evaluation, a warning says so (it stays until an evaluation beats the
        best one kept). With ``path`` this callback's own ``evaluations.npz``, its files are the run's and are
        written on; another ``path`` is copied, and this callback's folders must hold no earlier run's files (or
        ``overwrite=True``), as for a new run. The next ``learn()`` must start at step ``until`` or later.

        :param path: the stopped run's ``evaluations.npz``
        :param until: the step the continued model starts from (None: the last evaluation's, the step of the
            ``last_model.zip`` this callback saved there)
        """
        if until is not None:
            check_number("until", until, 0, integer=True)
        with np.load(path) as saved:
            missing = [key for key in ("timesteps", "results", "ep_lengths") if key not in saved]
            if missing:
                raise ValueError(
                    f"{path} holds no {', '.join(missing)}: give the evaluations.npz an EvalCallback wrote"
                )
            n_rows = len(saved["timesteps"])
            uneven = [key for key in ("normalized_results", "successes") if key in saved and len(saved[key]) != n_rows]
            if uneven:  # SB3 writes success rows only for evaluations that report them: they cannot be matched up
                raise ValueError(
                    f"{path}: {', '.join(uneven)} has not one row per evaluation ({n_rows}): continue it with "
                    "another callback's log_path, or start the run again"
                )
            if "normalized_results" in saved and self.references is None:  # its next write would drop them
                raise ValueError(
                    f"{path} holds normalised scores, but this callback has no reference scores to go on with: "
                    "pass dataset= or ref_min_score= and ref_max_score="
                )
            if until is None:
                until = int(saved["timesteps"].max()) if n_rows else 0
            keep = saved["timesteps"] <= until
            self.evaluations_timesteps = saved["timesteps"][keep].tolist()
            self.evaluations_results = saved["results"][keep].tolist()
            self.evaluations_length = saved["ep_lengths"][keep].tolist()
            if "normalized_results" in saved:
                self.evaluations_normalized = saved["normalized_results"][keep].tolist()
            elif self.references is not None:
                self.evaluations_normalized = [
                    normalized_score(returns, None, *self.references).tolist() for returns in self.evaluations_results
                ]
            if "successes" in saved:
                self.evaluations_successes = saved["successes"][keep].tolist()
        self._warn_of_a_dropped_best_model(until)
        if self.evaluations_results:
            self.best_mean_reward = max(float(np.mean(returns)) for returns in self.evaluations_results)
            self.last_mean_reward = float(np.mean(self.evaluations_results[-1]))
        if self.evaluations_normalized:
            self.last_normalized_score = float(np.mean(self.evaluations_normalized[-1]))
        own = self._evaluations_file()
        self._continues = own is not None and os.path.exists(own) and os.path.samefile(path, own)
        self._continued_from = until

    def _warn_of_a_dropped_best_model(self, until: int) -> None:
        """Warn when ``best_model.zip`` is the model of a step after ``until``, whose evaluation is dropped.

        :param until: the step the continued model starts from
        """
        if self.best_model_save_path is None:
            return
        best = os.path.join(self.best_model_save_path, "best_model.zip")
        step = read_saved_data(best).get("num_timesteps") if os.path.exists(best) else None
        if isinstance(step, int) and step > until:
            warnings.warn(
                f"{best} is the model of step {step}, whose evaluation is dropped (after until={until}): it stays "
                "until an evaluation beats the best one kept",
                stacklevel=2,
            )

    def _on_step(self) -> bool:
        # EvalCallback records and dumps the logger inside its _on_step, so the normalised score must be recorded
        # between evaluate_policy and the dump: this mirrors EvalCallback._on_step (SB3 2.x) with that addition.
        if not (self.eval_freq > 0 and self.n_calls % self.eval_freq == 0):
            return True
        if self.model.get_vec_normalize_env() is not None:
            try:
                sync_envs_normalization(self.training_env, self.eval_env)
            except AttributeError as e:
                raise AssertionError("Training and eval env are not wrapped the same way (VecNormalize).") from e
        self._is_success_buffer = []
        if self.eval_seed is not None:
            self.eval_env.seed(self.eval_seed + self.num_timesteps)
        episode_rewards, episode_lengths = evaluate_policy(
            self.model,
            self.eval_env,
            n_eval_episodes=self.n_eval_episodes,
            render=self.render,
            deterministic=self.deterministic,
            return_episode_rewards=True,
            warn=self.warn,
            callback=self._log_success_callback,
        )
        assert isinstance(episode_rewards, list) and isinstance(episode_lengths, list)
        scores = None if self.references is None else normalized_score(episode_rewards, None, *self.references)
        evaluations_file = self._evaluations_file()
        if evaluations_file is not None:
            self._save_evaluations(evaluations_file, episode_rewards, episode_lengths, scores)
        mean_reward = float(np.mean(episode_rewards))
        self.last_mean_reward = mean_reward
        self._log_evaluation(episode_rewards, episode_lengths, scores)

        continue_training = True
        if self.best_model_save_path is not None:
            self._save_model("last_model.zip")
        if mean_reward > self.best_mean_reward:
            if self.verbose >= 1:
                print("New best mean reward!")
            if self.best_model_save_path is not None:
                self._save_model("best_model.zip")
            self.best_mean_reward = mean_reward
            if self.callback_on_new_best is not None:
                continue_training = self.callback_on_new_best.on_step()
        if self.callback is not None:
            continue_training = continue_training and self._on_event()
        return continue_training

    def _save_evaluations(
        self, path: str, episode_rewards: list[float], episode_lengths: list[int], scores: np.ndarray | None
    ) -> None:
        """Append this evaluation to EvalCallback's arrays (and the normalised scores), and write them atomically.

        :param path: the ``evaluations.npz`` to write (``_evaluations_file()``)
        :param episode_rewards: the episode returns
        :param episode_lengths: the episode lengths
        :param scores: their normalised scores (None without reference scores)
        """
        self.evaluations_timesteps.append(self.num_timesteps)
        self.evaluations_results.append(episode_rewards)
        self.evaluations_length.append(episode_lengths)
        kwargs: dict[str, Any] = {}
        if len(self._is_success_buffer) > 0:
            self.evaluations_successes.append(self._is_success_buffer)
            kwargs["successes"] = self.evaluations_successes
        if scores is not None:
            self.evaluations_normalized.append(scores.tolist())
            kwargs["normalized_results"] = self.evaluations_normalized
        arrays = {
            "timesteps": self.evaluations_timesteps,
            "results": self.evaluations_results,
            "ep_lengths": self.evaluations_length,
            **kwargs,
        }
        atomic_save(path, lambda file: np.savez(file, **arrays))

    def _log_evaluation(
        self, episode_rewards: list[float], episode_lengths: list[int], scores: np.ndarray | None
    ) -> None:
        """Print (verbose) and record this evaluation's results, then dump the logger, as EvalCallback does.

        :param episode_rewards: the episode returns
        :param episode_lengths: the episode lengths
        :param scores: their normalised scores (None without reference scores)
        """
        mean_reward, std_reward = float(np.mean(episode_rewards)), float(np.std(episode_rewards))
        if self.verbose >= 1:
            print(f"Eval num_timesteps={self.num_timesteps}, episode_reward={mean_reward:.2f} +/- {std_reward:.2f}")
            print(f"Episode length: {np.mean(episode_lengths):.2f} +/- {np.std(episode_lengths):.2f}")
        self.logger.record("eval/mean_reward", mean_reward)
        self.logger.record("eval/mean_ep_length", float(np.mean(episode_lengths)))
        if scores is not None:
            self.last_normalized_score = float(np.mean(scores))
            if self.verbose >= 1:
                print(f"Normalized score: {self.last_normalized_score:.2f} +/- {np.std(scores):.2f}")
            self.logger.record("eval/normalized_score", self.last_normalized_score)
            self.logger.record("eval/normalized_score_std", float(np.std(scores)))
        if len(self._is_success_buffer) > 0:
            success_rate = float(np.mean(self._is_success_buffer))
            if self.verbose >= 1:
                print(f"Success rate: {100 * success_rate:.2f}%")
            self.logger.record("eval/success_rate", success_rate)
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(self.num_timesteps)

    def _save_model(self, name: str) -> None:
        """
        Save the model as ``best_model_save_path/name``, atomically: the previous file stays whole on any failure.

        :param name: File name, with its ``.zip`` suffix.
        """
        assert self.best_model_save_path is not None
        atomic_save(os.path.join(self.best_model_save_path, name), self.model.save)
