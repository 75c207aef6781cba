"""Behaviour policies of the datasets: train them online with SB3 SAC, export their actors, load them back.

A behaviour run writes ``<prefix>-<steps>.zip`` checkpoints and ``<prefix>-returns.csv``
(:func:`train_behavior`); a policy is then named by a checkpoint, an exported actor (:func:`export_policy`), a
level shipped with the package (``sb3_dasp/data``) or ``"random"`` (:func:`load_policy`).
"""

from __future__ import annotations

import csv
import re
import time
import zipfile
from pathlib import Path
from typing import cast

import gymnasium as gym
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.sac.policies import Actor

from sb3_dasp.common.atomic import atomic_save
from sb3_dasp.common.saving import read_saved_data
from sb3_dasp.common.validation import check_bool, check_number
from sb3_dasp.datasets.references import check_env_id

#: Folder of the behaviour policies shipped with the package (``<prefix>-<level>-policy.zip``).
DATA_DIR = Path(__file__).resolve().parent.parent / "data"

#: A policy argument: ``"random"``, a shipped level (``"medium"``), or the path of an SB3 model or actor zip.
PolicyLike = str | Path


def checkpoint_prefix(env_id: str) -> str:
    """
    File name prefix of the behaviour checkpoints of an environment.

    ``Hopper-v5`` gives ``hopper-v5``, ``ALE/Pong-v5`` gives ``ale-pong-v5``.

    :param env_id: Gymnasium environment id.
    :return: The prefix, as in ``hopper-v5-125000.zip`` and ``hopper-v5-returns.csv``.
    """
    return env_id.lower().replace("/", "-")


class CheckpointEvalCallback(BaseCallback):
    """
    Every ``every`` steps, save the model and append its evaluated return to a CSV file.

    The checkpoint is taken at the end of the rollout containing the step (for SAC's default ``train_freq=1``,
    right after the step, before the gradient step). The CSV has no header; its columns are steps, mean return,
    std of the return and unix time.

    :param every: Number of environment steps between two checkpoints.
    :param out_dir: Folder of the checkpoints (``<prefix>-<steps>.zip``) and of ``<prefix>-returns.csv``.
    :param prefix: File name prefix.
    :param eval_env: Environment the policy is evaluated in.
    :param n_eval_episodes: Number of deterministic evaluation episodes per checkpoint.
    :param save_replay_buffer: Also save the replay buffer beside each checkpoint
        (``<prefix>-<steps>-replay_buffer.pkl``), for a medium-replay dataset.
    :param verbose: Verbosity level: 0 none, 1 one line per checkpoint.
    """

    def __init__(
        self,
        every: int,
        out_dir: str | Path,
        prefix: str,
        eval_env: gym.Env | VecEnv,
        n_eval_episodes: int = 10,
        save_replay_buffer: bool = False,
        verbose: int = 0,
    ):
        check_number("every", every, 1, integer=True)
        check_number("n_eval_episodes", n_eval_episodes, 1, integer=True)
        super().__init__(verbose)
        self.every = every
        self.out_dir = Path(out_dir)
        self.prefix = prefix
        self.eval_env = eval_env
        self.n_eval_episodes = n_eval_episodes
        self.save_replay_buffer = save_replay_buffer
        self.csv_path = self.out_dir / f"{prefix}-returns.csv"
        self.due = False

    def _on_step(self) -> bool:
        self.due = self.due or self.num_timesteps % self.every == 0
        return True

    def _on_rollout_end(self) -> None:
        # After the rollout the replay buffer holds the transition of the checkpoint's last step.
        if not self.due:
            return
        self.due = False
        stem = self.out_dir / f"{self.prefix}-{self.num_timesteps}"
        atomic_save(f"{stem}.zip", self.model.save)  # a killed run leaves whole checkpoints only
        if self.save_replay_buffer:
            atomic_save(f"{stem}-replay_buffer.pkl", cast(OffPolicyAlgorithm, self.model).save_replay_buffer)
        mean, std = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.n_eval_episodes, deterministic=True)
        with self.csv_path.open("a", newline="") as file:
            csv.writer(file).writerow([self.num_timesteps, f"{mean:.1f}", f"{std:.1f}", int(time.time())])
        self.logger.record("checkpoint/mean_return", mean)
        if self.verbose >= 1:
            print(f"{self.num_timesteps} steps: return {mean:.1f} +- {std:.1f} -> {stem}.zip")


def train_behavior(
    env_id: str = "Hopper-v5",
    steps: int = 400_000,
    every: int = 25_000,
    out_dir: str | Path = "behavior",
    seed: int = 0,
    learning_starts: int = 10_000,
    n_eval_episodes: int = 10,
    save_replay_buffer: bool = False,
    verbose: int = 1,
    force: bool = False,
) -> Path:
    """
    Train SB3 SAC online, saving a checkpoint and its evaluated return every ``every`` steps.

    :param env_id: Gymnasium environment id.
    :param steps: Total number of environment steps.
    :param every: Number of steps between two checkpoints.
    :param out_dir: Folder of the checkpoints and of the returns CSV (created if needed).
    :param seed: Seed of SAC, of the training environment and (plus one) of the evaluation environment.
    :param learning_starts: SAC's number of random steps before learning starts.
    :param n_eval_episodes: Number of deterministic evaluation episodes per checkpoint.
    :param save_replay_buffer: Also save the replay buffer at each checkpoint.
    :param verbose: Verbosity level.
    :param force: Remove an earlier run's checkpoints and returns CSV of this environment in ``out_dir`` first
        (without it they are refused: the run would overwrite some and mix its returns with theirs).
    :return: Path of the returns CSV.
    """
    check_env_id(env_id)
    check_number("steps", steps, 1, integer=True)
    check_number("every", every, 1, integer=True)
    check_number("seed", seed, 0, 2**32 - 2, integer=True)  # the evaluation env takes seed + 1
    check_number("learning_starts", learning_starts, 0, integer=True)
    check_number("n_eval_episodes", n_eval_episodes, 1, integer=True)
    check_bool("save_replay_buffer", save_replay_buffer)
    check_number("verbose", verbose, 0, integer=True)
    check_bool("force", force)  # every argument is checked before an earlier run's files are removed
    if steps % every != 0:
        raise ValueError(
            f"steps={steps} is not a multiple of every={every} (--steps, --every): the last {steps % every} steps "
            "would not be checkpointed; pass a multiple"
        )
    if learning_starts >= steps:
        raise ValueError(
            f"learning_starts={learning_starts} is not below steps={steps} (--learning-starts, --steps): every "
            "checkpoint would be a random policy"
        )
    out = Path(out_dir)
    prefix = checkpoint_prefix(env_id)
    written = re.compile(rf"{re.escape(prefix)}-(\d+\.zip|\d+-replay_buffer\.pkl|returns\.csv)")  # what a run writes
    earlier = sorted(path for path in out.glob(f"{prefix}-*") if written.fullmatch(path.name))
    if earlier and not force:
        raise FileExistsError(
            f"{out} holds an earlier {env_id} run ({earlier[0].name}, ... {len(earlier)} files): pass --force to "
            "replace it, or another --out."
        )
    for path in earlier:
        path.unlink()
    out.mkdir(parents=True, exist_ok=True)
    callback = CheckpointEvalCallback(
        every,
        out,
        prefix,
        make_vec_env(env_id, n_envs=1, seed=seed + 1),
        n_eval_episodes=n_eval_episodes,
        save_replay_buffer=save_replay_buffer,
        verbose=verbose,
    )
    model = SAC("MlpPolicy", env_id, learning_starts=learning_starts, seed=seed, verbose=0)
    model.learn(total_timesteps=steps, callback=callback)
    return callback.csv_path


def export_policy(checkpoint: str | Path, out_path: str | Path, force: bool = False) -> Path:
    """
    Save the actor of an SB3 SAC checkpoint alone (weights and constructor arguments, no critic nor optimizer).

    The file is loadable with ``Actor.load(path)`` and accepted by :func:`load_policy`, hence by
    :func:`sb3_dasp.datasets.collect`, as a policy.

    :param checkpoint: Path of an SB3 SAC model zip.
    :param out_path: Path of the actor file to write (``.zip``).
    :param force: Replace an existing file at ``out_path``.
    :return: ``out_path``.
    """
    check_bool("force", force)
    out = Path(out_path)
    if out.exists() and not force:
        raise FileExistsError(f"{out} exists: pass --force to replace it, or another --out.")
    data = read_saved_data(checkpoint)  # refuses what is no SB3 zip, naming it
    if "algorithm" in data:
        raise ValueError(
            f"{checkpoint} is a {data['algorithm']} model of sb3_dasp: pass the zip itself to collect --policy, or "
            "export its actor for deployment with python -m sb3_dasp.export"
        )
    policy_class = data.get("policy_class")
    module = policy_class.get("__module__", "") if isinstance(policy_class, dict) else ""
    if not module.startswith("stable_baselines3.sac"):
        raise ValueError(f"{checkpoint} holds a policy of {module or 'no known module'}, not SB3 SAC's: give a SAC zip")
    # SB3 annotates BaseModel.save(path: str), but th.save, which it calls, takes the file object as well
    atomic_save(out, SAC.load(checkpoint, device="cpu").actor.save)  # type: ignore[arg-type]
    return out


def shipped_policy_path(env_id: str = "Hopper-v5", level: str = "medium") -> Path:
    """
    Path of a behaviour policy shipped with the package.

    :param env_id: Gymnasium environment id.
    :param level: Level of the policy, e.g. ``"medium"``.
    :return: ``sb3_dasp/data/<prefix>-<level>-policy.zip`` (it may not exist).
    """
    return DATA_DIR / f"{checkpoint_prefix(env_id)}-{level}-policy.zip"


def load_policy(policy: PolicyLike, env_id: str = "Hopper-v5") -> SAC | Actor | None:
    """
    Load a behaviour policy and check that its spaces fit the environment.

    :param policy: ``"random"`` (returns ``None``), the level of a shipped policy (``"medium"``), the path of an
        SB3 SAC model zip (``SAC.load``), of a model zip of this package (loaded by its own algorithm), or of an
        actor file written by :func:`export_policy` (``Actor.load``).
    :param env_id: Gymnasium environment id the policy will act in.
    :return: An object with ``predict(observations, deterministic)``, or ``None`` for uniform random actions.
    """
    if str(policy) == "random":
        return None
    path = Path(policy)
    if not path.exists() and shipped_policy_path(env_id, str(policy)).exists():
        path = shipped_policy_path(env_id, str(policy))
    if not path.is_file():
        shipped = sorted(p.name for p in DATA_DIR.glob("*-policy.zip"))
        raise FileNotFoundError(
            f"Policy {str(policy)!r} is neither 'random', a shipped level for {env_id} (shipped: {shipped}) "
            "nor an existing file: give the path of an SB3 SAC zip or of an exported actor."
        )
    with path.open("rb") as file:  # an SB3 model zip has a "data" member, a torch file (the actor) does not
        is_model = zipfile.is_zipfile(file) and "data" in zipfile.ZipFile(file).namelist()
    if is_model and "algorithm" in read_saved_data(path):  # a model of this package (SACN, ..., DASP)
        from sb3_dasp.export import algorithm_of_zip  # imported here: the algorithms import this subpackage

        return _check_policy_spaces(algorithm_of_zip(path).load(path, device="cpu"), path, env_id)
    try:
        model = SAC.load(path, device="cpu") if is_model else Actor.load(str(path), device="cpu")
    except Exception as error:  # a damaged zip, or a file of another kind: torch and SB3 raise many types
        raise ValueError(
            f"Policy {path} is neither an SB3 SAC model zip nor an actor file ({type(error).__name__}: {error}): "
            "give a train-behavior checkpoint, a model zip of sb3_dasp or an export-policy file."
        ) from None
    return _check_policy_spaces(model, path, env_id)


def _check_policy_spaces(model: SAC | Actor, path: Path, env_id: str) -> SAC | Actor:
    """Refuse a policy whose spaces are not the environment's.

    :param model: the loaded policy
    :param path: its file, named in the error
    :param env_id: the environment it will act in
    :return: ``model``
    """
    env = gym.make(env_id)
    try:
        for name in ("observation_space", "action_space"):
            if getattr(model, name) != getattr(env, name):
                raise ValueError(
                    f"Policy {path} has {name} {getattr(model, name)} but {env_id} has {getattr(env, name)}: "
                    f"use a policy trained on {env_id}."
                )
    finally:
        env.close()
    return model
