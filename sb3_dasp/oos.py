"""Out-of-sample MuJoCo (OOS-MuJoCo): perturbed evaluation of the DASP paper (section 5.2, Table 2).

Two perturbations are available, both triggered once per episode after ``start_step`` agent steps:

- ``"freeze"`` reproduces the published OOS-MuJoCo protocol of the OSR paper's code (``sampler.py``,
  ``TrajSampler.sample`` with ``knock_level``): after 500 agent steps the environment is stepped 5 / 10 / 15 extra
  times (slight / moderate / large) with zero actions and the rewards of those steps are dropped. The agent
  then acts on the observation reached after the freeze. No force is applied: the robot falls or drifts on its
  own while uncontrolled.
- ``"push"`` is a real external force, the honest version of the paper's description ("external forces pushing the
  agent"): a horizontal force of a multiple of the robot's weight is applied to the torso body
  (``data.xfrc_applied``) during ``push_steps`` agent steps, then cleared. The agent keeps acting and its rewards are
  kept.
"""

import warnings
from collections.abc import Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_dasp.common.validation import check_bool, check_choice, check_number
from sb3_dasp.evaluation import DatasetLike, evaluate_normalized, reference_scores

OOS_LEVELS = ("slight", "moderate", "large")
#: Agent steps before the perturbation, OSR's protocol.
DEFAULT_START_STEP = 500
#: Agent steps the force of the ``"push"`` mode lasts.
DEFAULT_PUSH_STEPS = 5
#: Direction of the force of the ``"push"`` mode, world frame: backwards, against the direction of running.
DEFAULT_PUSH_DIRECTION = (-1.0, 0.0, 0.0)
OOS_MODES = ("freeze", "push")

#: Extra zero-action environment steps of the ``"freeze"`` mode (OSR: ``knock_level * 5``).
FREEZE_STEPS = {"slight": 5, "moderate": 10, "large": 15}

#: Force of the ``"push"`` mode, as a multiple of the robot's weight ``m * g`` (``model.body_subtreemass`` of the
#: torso, the root of the robot), per level. With the default 5 steps, backwards, that is:
#:
#: - Hopper-v5 (15.8 kg; 5 steps = 0.04 s): 77.6 / 155.2 / 310.4 N.
#: - Walker2d-v5 (23.7 kg; 0.04 s): 116.1 / 232.3 / 464.5 N.
#: - HalfCheetah-v5 (14.0 kg; 5 steps = 0.25 s, six times longer): 68.7 / 137.3 / 274.7 N. HalfCheetah never
#:   terminates: a push only costs speed.
#:
#: The levels are graded so that a trained Hopper-v5 policy rarely falls at ``"slight"`` and mostly falls at
#: ``"large"``; the calibration (speed lost and falls per level) is in ``benchmarks/RESULTS.md``.
PUSH_WEIGHT_MULTIPLES = {"slight": 0.5, "moderate": 1.0, "large": 2.0}


class OOSWrapper(gym.Wrapper):
    """
    Perturb a MuJoCo locomotion episode once, after ``start_step`` agent steps (OOS-MuJoCo).

    The perturbation starts at the end of the agent's ``start_step``-th step. A freeze happens inside that step, so
    the observation it returns, and the agent's next decision, already see its effect (as in OSR, where the policy
    acts on the observation reached after the freeze); a push's force acts from the next step on, so the agent's
    next decision is made before it has moved the body.

    ``"freeze"``: the wrapped env is stepped ``FREEZE_STEPS[level]`` (5 / 10 / 15) extra times with zero actions
    inside the agent's ``start_step``-th step; their rewards are dropped (reported in ``info["oos_dropped_reward"]``)
    and, if the env terminates or truncates during the freeze, the episode ends there. OSR adds uniform noise in
    [0, 1e-3) to the zero action and ignores terminations during the freeze; zeros and ending the episode are the
    deterministic, Gymnasium-conformant equivalent.

    Time limit: OSR steps the raw env for 1000 agent steps, so the freeze steps do not count toward the limit. To get
    the same, put this wrapper *inside* ``TimeLimit`` (``make_oos_env`` does so). Wrapped around a ``TimeLimit``, the
    freeze steps count toward the limit and the episode is truncated up to 15 agent steps early (a warning says so).

    ``"push"``: a force of ``PUSH_WEIGHT_MULTIPLES[level]`` (0.5 / 1 / 2) times the robot's weight, along
    ``push_direction`` (world frame; default backwards, against the direction of running), is applied to the body
    named ``"torso"`` during the ``push_steps`` agent steps after the ``start_step``-th one, then cleared. The agent
    keeps acting and all rewards are kept; the step count is unchanged, so the TimeLimit placement does not matter.

    :param env: The environment to perturb: a Gymnasium MuJoCo env (``"push"`` needs a body named ``"torso"``).
    :param level: Perturbation level, one of ``"slight"``, ``"moderate"``, ``"large"``.
    :param mode: ``"freeze"`` (OSR protocol) or ``"push"`` (external force on the torso).
    :param start_step: Number of agent steps after which the perturbation starts.
    :param push_steps: Number of agent steps the force of ``"push"`` lasts (ignored by ``"freeze"``).
    :param push_direction: Direction of the force of ``"push"`` in the world frame (normalised; ignored by
        ``"freeze"``).
    """

    def __init__(
        self,
        env: gym.Env,
        level: str = "slight",
        mode: str = "freeze",
        start_step: int = DEFAULT_START_STEP,
        push_steps: int = DEFAULT_PUSH_STEPS,
        push_direction: tuple[float, float, float] = DEFAULT_PUSH_DIRECTION,
    ):
        super().__init__(env)
        check_choice("level", level, OOS_LEVELS)
        check_choice("mode", mode, OOS_MODES)
        check_number("start_step", start_step, 1, integer=True)
        check_number("push_steps", push_steps, 1, integer=True)
        time_limit = _time_limit(env)
        _check_start_before_limit(start_step, time_limit, "the episode limit", "of the TimeLimit this wraps")
        self.level = level
        self.mode = mode
        self.start_step = start_step
        self.push_steps = push_steps
        #: Agent steps taken in the current episode.
        self.n_agent_steps = 0
        #: Episodes, since the wrapper was made, that lasted long enough to be perturbed.
        self.n_perturbed_episodes = 0
        if mode == "freeze":
            self.freeze_steps = FREEZE_STEPS[level]
            if time_limit is not None:
                warnings.warn(
                    "OOSWrapper(mode='freeze') wraps a TimeLimit: the freeze steps count toward the time limit, "
                    "unlike OSR's protocol. Put the wrapper inside TimeLimit (see make_oos_env) to reproduce it.",
                    UserWarning,
                    stacklevel=2,
                )
        else:
            model = getattr(env.unwrapped, "model", None)
            body_names = [] if model is None else [model.body(i).name for i in range(model.nbody)]
            if model is None or "torso" not in body_names:
                raise ValueError(
                    f"OOSWrapper(mode='push') needs a MuJoCo body named 'torso' in {env.unwrapped}, found "
                    f"{body_names or 'no MuJoCo model'}; use mode='freeze' for this environment."
                )
            self.torso_id = model.body("torso").id
            direction = np.asarray(push_direction, dtype=np.float64)
            norm = np.linalg.norm(direction)
            if direction.shape != (3,) or not np.isfinite(direction).all() or norm == 0:
                raise ValueError(f"push_direction must be a finite, non-zero 3D vector, got {push_direction}.")
            weight = model.body_subtreemass[self.torso_id] * np.linalg.norm(model.opt.gravity)
            #: The force applied to the torso during the push, in Newtons (world frame).
            self.push_force = PUSH_WEIGHT_MULTIPLES[level] * weight * direction / norm

    def _set_torso_force(self, force: np.ndarray) -> None:
        self.env.unwrapped.data.xfrc_applied[self.torso_id, :3] = force  # type: ignore[attr-defined]  # MuJoCo env

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """
        Reset the environment and the perturbation schedule.

        :param seed: Passed to the wrapped env's ``reset``.
        :param options: Passed to the wrapped env's ``reset``.
        :return: The first observation and the info dict.
        """
        self.n_agent_steps = 0
        if self.mode == "push":
            self._set_torso_force(np.zeros(3))
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """
        Step the environment with the agent's action, applying the perturbation when it is due.

        :param action: The agent's action.
        :return: Observation, reward (without the freeze steps' rewards), terminated, truncated, info.
        """
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.n_agent_steps += 1
        if terminated or truncated:
            return obs, reward, terminated, truncated, info
        if self.n_agent_steps == self.start_step:
            self.n_perturbed_episodes += 1
        if self.mode == "freeze" and self.n_agent_steps == self.start_step:
            space = self.action_space
            assert space.shape is not None  # the Box actions of a MuJoCo env
            zero_action = np.zeros(space.shape, dtype=space.dtype)
            dropped = 0.0
            for _ in range(self.freeze_steps):
                obs, frozen_reward, terminated, truncated, info = self.env.step(zero_action)
                dropped += float(frozen_reward)
                if terminated or truncated:
                    break
            info = {**info, "oos_dropped_reward": dropped}
        elif self.mode == "push" and self.n_agent_steps == self.start_step:
            self._set_torso_force(self.push_force)
        elif self.mode == "push" and self.n_agent_steps == self.start_step + self.push_steps:
            self._set_torso_force(np.zeros(3))
        return obs, reward, terminated, truncated, info


def _check_start_before_limit(start_step: int, limit: int | None, limit_name: str, where: str = "") -> None:
    """Refuse a start step at or past an episode limit: no episode would be perturbed.

    :param start_step: the perturbation's start step
    :param limit: the episode limit (None: no limit, nothing to refuse)
    :param limit_name: how the message names the limit
    :param where: where the limit comes from, after its steps in the message
    """
    if limit is not None and start_step >= limit:
        raise ValueError(
            f"start_step={start_step} is not below {limit_name} of {limit} steps{' ' + where if where else ''}: no "
            f"episode would be perturbed; pass a start_step below {limit} (the protocol's is {DEFAULT_START_STEP})"
        )


def _time_limit(env: gym.Env) -> int | None:
    """The episode limit of the first ``TimeLimit`` among the wrappers of ``env`` (None without one)."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, TimeLimit):
            return int(env._max_episode_steps)
        env = env.env
    return None


def make_oos_env(
    env_id: str,
    level: str = "slight",
    mode: str = "freeze",
    start_step: int = DEFAULT_START_STEP,
    push_steps: int = DEFAULT_PUSH_STEPS,
    push_direction: tuple[float, float, float] = DEFAULT_PUSH_DIRECTION,
) -> gym.Env:
    """
    Make ``env_id`` with ``OOSWrapper`` inside its registered time limit (OSR's protocol: the freeze steps do not
    count toward the limit, the agent always gets its full episode).

    :param env_id: Gymnasium id of a MuJoCo env, e.g. ``"Hopper-v5"``.
    :param level: Perturbation level, one of ``"slight"``, ``"moderate"``, ``"large"``.
    :param mode: ``"freeze"`` or ``"push"``, see ``OOSWrapper``.
    :param start_step: Number of agent steps after which the perturbation starts.
    :param push_steps: Number of agent steps the force of ``"push"`` lasts.
    :param push_direction: Direction of the force of ``"push"`` in the world frame (normalised).
    :return: ``TimeLimit(OOSWrapper(env))`` (no TimeLimit when the env registers no ``max_episode_steps``).
    """
    check_number("start_step", start_step, 1, integer=True)  # before it is compared with the episode limit
    max_episode_steps = gym.spec(env_id).max_episode_steps
    _check_start_before_limit(start_step, max_episode_steps, f"{env_id}'s episode limit")
    env = OOSWrapper(gym.make(env_id, max_episode_steps=-1), level, mode, start_step, push_steps, push_direction)
    return TimeLimit(env, max_episode_steps) if max_episode_steps is not None else env


def evaluate_oos(
    model: BaseAlgorithm,
    env_id: str,
    levels: Sequence[str] = OOS_LEVELS,
    modes: Sequence[str] = OOS_MODES,
    n_eval_episodes: int = 10,
    dataset: DatasetLike = None,
    seed: int = 0,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    start_step: int = DEFAULT_START_STEP,
    push_steps: int = DEFAULT_PUSH_STEPS,
    deterministic: bool = True,
    push_direction: tuple[float, float, float] = DEFAULT_PUSH_DIRECTION,
) -> list[dict[str, Any]]:
    """
    OOS-MuJoCo evaluation (paper Table 2): score of a policy on the clean env and under each perturbation.

    Every condition uses the same ``seed``, hence the same initial states (and, with ``deterministic=False``, the
    same draws of torch's random stream for the actions, so that a call is reproducible; torch's global stream is
    left as it was). The decrease is
    ``100 * (clean - perturbed) / |clean|`` of the score (the paper's formula, with ``clean`` this model's own clean
    score on the same seeds, where the paper's Table 2 divides by its standard-benchmark score of Table 1;
    ``|clean|`` keeps a drop positive when the clean score is negative; NaN when it is 0). Episodes that end before
    ``start_step`` are never perturbed and count as copies of their clean ones: ``perturbed_fraction`` says how many
    were perturbed (a policy that falls early is not tested by OOS-MuJoCo).

    :param model: Anything with SB3's ``predict``.
    :param env_id: Gymnasium id of a MuJoCo env, e.g. ``"Hopper-v5"``.
    :param levels: Levels to evaluate, among ``"slight"``, ``"moderate"``, ``"large"``.
    :param modes: Modes to evaluate, among ``"freeze"`` (OSR protocol) and ``"push"`` (force on the torso).
    :param n_eval_episodes: Episodes per condition.
    :param dataset: Minari dataset, or the id of a locally stored one, holding reference scores: scores are then
        normalised (D4RL scale), else they are raw returns.
    :param seed: Seed of the first reset of every condition (and of the sampled actions' stream).
    :param ref_min_score: Return of the random policy (score 0), when no dataset is given.
    :param ref_max_score: Return of the expert policy (score 100), when no dataset is given.
    :param start_step: Number of agent steps after which the perturbation starts.
    :param push_steps: Number of agent steps the force of ``"push"`` lasts.
    :param deterministic: Whether to use deterministic actions.
    :param push_direction: Direction of the force of ``"push"`` in the world frame (normalised).
    :return: One dict per condition, the clean one first (``mode`` and ``level`` ``None``), with keys ``env_id``,
        ``mode``, ``level``, ``score``, ``score_std``, ``score_kind`` (``"normalized"`` or ``"return"``),
        ``mean_return``, ``std_return``, ``mean_episode_length``, ``perturbed_fraction`` and ``decrease`` (%).
    """
    for name, choices, options in (("levels", levels, OOS_LEVELS), ("modes", modes, OOS_MODES)):
        if isinstance(choices, str):  # it would be read one letter at a time
            raise ValueError(f"{name}={choices!r} must be a sequence of names: pass {name}=({choices!r},)")
        for choice in choices:  # also when the other list is empty and no wrapper is made
            check_choice(name[:-1], choice, options)
    check_number("seed", seed, 0, integer=True)
    check_number("n_eval_episodes", n_eval_episodes, 1, integer=True)  # before the environments are made
    check_bool("deterministic", deterministic)
    references = reference_scores(dataset, ref_min_score, ref_max_score)
    ref_min, ref_max = (None, None) if references is None else references
    conditions: list[tuple[str | None, str | None]] = [(None, None)]
    conditions += [(mode, level) for mode in modes for level in levels]
    envs: list[Monitor] = []
    rows: list[dict[str, Any]] = []
    try:
        for mode, level in conditions:  # every env first: its wrapper checks the settings before any episode runs
            envs.append(
                Monitor(
                    gym.make(env_id)
                    if mode is None or level is None
                    else make_oos_env(env_id, level, mode, start_step, push_steps, push_direction)
                )
            )
        for (mode, level), env in zip(conditions, envs, strict=True):
            # mypy infers no type for a lambda with a default argument (which binds this iteration's env)
            vec_env = DummyVecEnv([lambda env=env: env])  # type: ignore[misc]
            vec_env.seed(seed)
            with th.random.fork_rng():  # the same action draws in every condition; the caller's stream unchanged
                th.manual_seed(seed)
                result = evaluate_normalized(model, vec_env, None, n_eval_episodes, deterministic, ref_min, ref_max)
            perturbed = 0 if mode is None else vec_env.get_attr("n_perturbed_episodes")[0]
            kind = "return" if references is None else "normalized"
            score = result["mean_return"] if references is None else result["mean_normalized_score"]
            clean = score if mode is None else rows[0]["score"]
            rows.append(
                {
                    "env_id": env_id,
                    "mode": mode,
                    "level": level,
                    "score": score,
                    "score_std": result["std_return"] if references is None else result["std_normalized_score"],
                    "score_kind": kind,
                    "mean_return": result["mean_return"],
                    "std_return": result["std_return"],
                    "mean_episode_length": float(np.mean(result["episode_lengths"])),
                    "perturbed_fraction": perturbed / n_eval_episodes,
                    "decrease": 100.0 * (clean - score) / abs(clean) if clean != 0 else float("nan"),
                }
            )
    finally:  # every environment closed, also when an evaluation fails or is interrupted
        for env in envs:
            env.close()
    return rows
