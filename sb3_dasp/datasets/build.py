"""Build D4RL-style Minari datasets offline: behaviour training, collection, levels and the paper's variations.

Every dataset is written with Minari's own storage (:meth:`MinariStorage.new`, then
:meth:`MinariStorage.update_episodes` chunk by chunk) under ``$MINARI_DATASETS_PATH``, with ``ref_min_score`` /
``ref_max_score`` for :func:`minari.get_normalized_score` and its provenance in the dataset metadata (key
``"provenance"``) and description. It is written aside and published only once complete and verified, one build
of an id at a time (:mod:`sb3_dasp.datasets.publish`): a killed or failed build leaves the previous dataset, or none.
"""

from __future__ import annotations

import csv
import time
import zipfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import minari
import numpy as np
from minari import MinariDataset
from minari.data_collector import EpisodeBuffer
from minari.dataset.minari_storage import MinariStorage
from minari.utils import validate_datasets_to_combine
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import load_from_pkl
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.sac.policies import Actor

from sb3_dasp.common.atomic import atomic_save
from sb3_dasp.datasets.loading import resolve_dataset
from sb3_dasp.datasets.publish import StagedDataset, check_new_dataset_id, staged_dataset

#: D4RL's reference returns (random, expert) per environment name, used when none are given.
D4RL_REF_SCORES: dict[str, tuple[float, float]] = {
    "Hopper": (-20.272305, 3234.3),
    "HalfCheetah": (-280.178953, 12135.0),
    "Walker2d": (1.629008, 4592.3),
    "Ant": (-325.6, 3879.7),
}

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
    :return: Path of the returns CSV.
    """
    check_env_id(env_id)
    if every <= 0 or steps < every:
        raise ValueError(f"--every {every} must be positive and at most --steps {steps}.")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    callback = CheckpointEvalCallback(
        every,
        out,
        checkpoint_prefix(env_id),
        make_vec_env(env_id, n_envs=1, seed=seed + 1),
        n_eval_episodes=n_eval_episodes,
        save_replay_buffer=save_replay_buffer,
        verbose=verbose,
    )
    model = SAC("MlpPolicy", env_id, learning_starts=learning_starts, seed=seed, verbose=0)
    model.learn(total_timesteps=steps, callback=callback)
    return callback.csv_path


def export_policy(checkpoint: str | Path, out_path: str | Path) -> Path:
    """
    Save the actor of an SB3 SAC checkpoint alone (weights and constructor arguments, no critic nor optimizer).

    The file is loadable with ``Actor.load(path)`` and accepted by :func:`collect` as a policy.

    :param checkpoint: Path of an SB3 SAC model zip.
    :param out_path: Path of the actor file to write (``.zip``).
    :return: ``out_path``.
    """
    out = Path(out_path)
    # SB3 annotates BaseModel.save(path: str), but th.save, which it calls, takes the file object as well
    atomic_save(out, SAC.load(checkpoint, device="cpu").actor.save)  # type: ignore[arg-type]
    return out


def check_env_id(env_id: str) -> None:
    """
    Raise a clear error if ``env_id`` is not a registered Gymnasium environment.

    :param env_id: Gymnasium environment id.
    """
    if env_id not in gym.registry:
        raise ValueError(
            f"Unknown environment id {env_id!r}: use a registered Gymnasium id such as 'Hopper-v5' "
            "(see gymnasium.pprint_registry())."
        )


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
        SB3 SAC model zip (``SAC.load``) or of an actor file written by :func:`export_policy` (``Actor.load``).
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
    model = SAC.load(path, device="cpu") if is_model else Actor.load(str(path), device="cpu")
    env = gym.make(env_id)
    for name in ("observation_space", "action_space"):
        if getattr(model, name) != getattr(env, name):
            raise ValueError(
                f"Policy {path} has {name} {getattr(model, name)} but {env_id} has {getattr(env, name)}: "
                f"use a policy trained on {env_id}."
            )
    env.close()
    return model


def env_reference_scores(
    env_id: str = "Hopper-v5", ref_min_score: float | None = None, ref_max_score: float | None = None
) -> tuple[float | None, float | None, str]:
    """
    Reference returns of an environment id for :func:`minari.get_normalized_score` (for a dataset's metadata).

    :param env_id: Gymnasium environment id.
    :param ref_min_score: Return of a random policy; give it with ``ref_max_score`` or not at all.
    :param ref_max_score: Return of an expert policy.
    :return: ``(ref_min_score, ref_max_score, source)``: the given scores (source ``"given"``), else D4RL's for
        a known environment name (source ``"D4RL <name>"``), else ``(None, None, "none")``.
    """
    if (ref_min_score is None) != (ref_max_score is None):
        raise ValueError(
            f"Got ref_min_score={ref_min_score} and ref_max_score={ref_max_score}: give both or neither "
            "(neither uses D4RL's references for Hopper, HalfCheetah, Walker2d and Ant)."
        )
    if ref_min_score is not None and ref_max_score is not None:
        return float(ref_min_score), float(ref_max_score), "given"
    name = gym.envs.registration.parse_env_id(env_id)[1]
    if name in D4RL_REF_SCORES:
        return *D4RL_REF_SCORES[name], f"D4RL {name}"
    return None, None, "none"


def new_storage(
    data_path: str | Path,
    dataset_id: str,
    env_id: str,
    metadata: dict[str, Any],
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
) -> MinariStorage:
    """
    Create an empty HDF5 Minari storage with the metadata :func:`minari.create_dataset_from_buffers` would write.

    :param data_path: The dataset's ``data`` folder (created; its parent must exist).
    :param dataset_id: Minari dataset id.
    :param env_id: Gymnasium environment id of the data, also the evaluation environment.
    :param metadata: Further metadata: ``algorithm_name``, ``description``, ``provenance``, ...
    :param ref_min_score: Reference return of a random policy (stored with ``ref_max_score`` only).
    :param ref_max_score: Reference return of an expert policy (``None``: no reference scores).
    :return: The storage.
    """
    spec = gym.spec(env_id)
    storage = MinariStorage.new(data_path, env_spec=spec)
    scores: dict[str, Any] = {}
    if ref_max_score is not None:  # the keys minari.get_normalized_score reads, as Minari writes them
        scores = {"ref_min_score": ref_min_score, "ref_max_score": ref_max_score, "num_episodes_average_score": 100}
    storage.update_metadata(
        {
            "dataset_id": dataset_id,
            "minari_version": minari.__version__,
            "eval_env_spec": spec.to_json(),
            **scores,
            **metadata,
        }
    )
    return storage


class DatasetWriter:
    """
    Write episodes to a new Minari dataset in a staging folder, flushing them every ``chunk_steps`` transitions.

    The first flush creates the storage (:func:`new_storage`), the next ones append with
    :meth:`MinariStorage.update_episodes`. Publish the dataset with :meth:`StagedDataset.publish` afterwards.

    :param stage: The staging folder of the dataset (:func:`sb3_dasp.datasets.publish.staged_dataset`).
    :param env_id: Gymnasium environment id of the data (also the evaluation environment).
    :param provenance: Dataset-level metadata stored under the key ``"provenance"``.
    :param description: Description of the dataset.
    :param algorithm_name: Name of the behaviour policy or procedure.
    :param ref_min_score: Reference return of a random policy (``None`` with ``ref_max_score``: no references).
    :param ref_max_score: Reference return of an expert policy.
    :param chunk_steps: Number of transitions buffered in memory before they are written.
    """

    def __init__(
        self,
        stage: StagedDataset,
        env_id: str,
        provenance: dict[str, Any],
        description: str = "",
        algorithm_name: str = "",
        ref_min_score: float | None = None,
        ref_max_score: float | None = None,
        chunk_steps: int = 100_000,
    ):
        if chunk_steps < 1:
            raise ValueError(f"chunk_steps={chunk_steps} must be at least 1 (transitions buffered before a write).")
        self.stage = stage
        self.env_id = env_id
        self.provenance = provenance
        self.description = description
        self.algorithm_name = algorithm_name
        self.ref_min_score = ref_min_score
        self.ref_max_score = ref_max_score
        self.chunk_steps = chunk_steps
        self.pending: list[EpisodeBuffer] = []
        self.pending_steps = 0
        self.written_steps = 0
        self.storage: MinariStorage | None = None

    def add(self, episode: EpisodeBuffer) -> None:
        """
        Add one episode, flushing if enough transitions are pending.

        :param episode: The episode.
        """
        self.pending.append(episode)
        self.pending_steps += len(episode)
        if self.pending_steps >= self.chunk_steps:
            self.flush()

    def flush(self) -> None:
        """Write the pending episodes (creating the storage at the first call)."""
        if self.storage is None:
            self.storage = new_storage(
                self.stage.data_path,
                self.stage.dataset_id,
                self.env_id,
                {"algorithm_name": self.algorithm_name, "description": self.description, "provenance": self.provenance},
                self.ref_min_score,
                self.ref_max_score,
            )
        if self.pending:
            self.storage.update_episodes(self.pending)
        self.written_steps += self.pending_steps
        self.pending, self.pending_steps = [], 0

    def close(self, expected_steps: int | None = None) -> MinariDataset:
        """
        Write the pending episodes, check the dataset and publish it.

        :param expected_steps: Number of transitions the dataset must hold (default: the number added).
        :return: The dataset, as :func:`minari.load_dataset` loads it.
        """
        self.flush()
        return self.stage.publish(self.written_steps if expected_steps is None else expected_steps)


def _episode(
    observations: list, actions: list, rewards: list, terminations: list, truncations: list, seed: int | None = None
) -> EpisodeBuffer:
    return EpisodeBuffer(
        seed=seed,
        observations=np.asarray(observations),
        actions=np.asarray(actions),
        rewards=np.asarray(rewards),
        terminations=np.asarray(terminations),
        truncations=np.asarray(truncations),
    )


def rollout(
    envs: gym.vector.VectorEnv,
    policy: SAC | Actor | None,
    n_transitions: int,
    seed: int = 0,
    deterministic: bool = False,
) -> Iterator[EpisodeBuffer]:
    """
    Roll out a policy in a vector environment, one batched policy forward per step, episode by episode.

    Episodes are yielded whole as they end; once ``n_transitions`` transitions are done, the episodes still running
    (at most one per sub-environment) are yielded cut, with ``truncation=True`` on their last step.

    :param envs: Vector environment in ``AutoresetMode.SAME_STEP`` (see :func:`make_collection_envs`).
    :param policy: Policy from :func:`load_policy` (``None``: uniform random actions).
    :param n_transitions: Number of transitions.
    :param seed: Seed of the environments (sub-environment ``i`` gets ``seed + i``) and of the random actions.
    :param deterministic: Take the policy's deterministic action instead of sampling it.
    :return: An iterator over the episodes.
    """
    observations, _ = envs.reset(seed=seed)
    envs.action_space.seed(seed)
    running: list[tuple[list, list, list, list, list, int | None]] = [
        ([obs], [], [], [], [], seed + i) for i, obs in enumerate(observations)
    ]
    done = 0
    while done < n_transitions:
        if policy is None:
            actions = envs.action_space.sample()
        else:
            actions = policy.predict(observations, deterministic=deterministic)[0]
        observations, rewards, terminations, truncations, infos = envs.step(actions)
        for i in range(envs.num_envs):
            obs, acts, rews, terms, truncs, episode_seed = running[i]
            acts.append(actions[i])
            rews.append(rewards[i])
            terms.append(terminations[i])
            truncs.append(truncations[i])
            done += 1
            if terminations[i] or truncations[i]:
                obs.append(infos["final_obs"][i])
                yield _episode(obs, acts, rews, terms, truncs, episode_seed)
                running[i] = ([observations[i]], [], [], [], [], None)
            else:
                obs.append(observations[i])
            if done == n_transitions:
                break
    for obs, acts, rews, terms, truncs, episode_seed in running:
        if rews:
            truncs[-1] = True
            yield _episode(obs, acts, rews, terms, truncs, episode_seed)


def make_collection_envs(env_id: str = "Hopper-v5", n_envs: int = 16) -> gym.vector.VectorEnv:
    """
    Make the synchronous vector environment used for collection.

    :param env_id: Gymnasium environment id.
    :param n_envs: Number of sub-environments (the batch of one policy forward).
    :return: A ``SyncVectorEnv`` resetting sub-environments in the step that ends their episode.
    """
    if not hasattr(gym.vector, "AutoresetMode"):  # added in Gymnasium 1.1; 1.0 only resets on the next step
        raise RuntimeError(
            f"Collecting needs gymnasium>=1.1 (same-step autoreset of vector envs), found {gym.__version__}: "
            "pip install 'gymnasium[mujoco]>=1.1'."
        )
    return gym.make_vec(
        env_id,
        num_envs=n_envs,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
    )


def collect(
    env_id: str,
    dataset_id: str,
    policy: PolicyLike | Sequence[PolicyLike] = "random",
    size: int = 1_000_000,
    n_envs: int = 16,
    seed: int = 0,
    deterministic: bool = False,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    force: bool = False,
    chunk_steps: int = 100_000,
) -> MinariDataset:
    """
    Roll out one or several policies into a new Minari dataset.

    With several policies, the transitions are shared evenly between them, in order (e.g. a sequence of early
    checkpoints for a replay-like dataset); each policy's rollout starts new episodes. Policies act on CPU; with
    few cores, ``torch.set_num_threads(1)`` is much faster (the CLI sets it).

    :param env_id: Gymnasium environment id.
    :param dataset_id: Id of the new dataset, e.g. ``local/hopper/medium-v0``.
    :param policy: A policy or a sequence of policies, as accepted by :func:`load_policy`.
    :param size: Total number of transitions.
    :param n_envs: Number of sub-environments stepped together.
    :param seed: Seed of the environments, of the random actions and of the policy's action sampling.
    :param deterministic: Take the policies' deterministic actions (default: sample them, as D4RL did).
    :param ref_min_score: Reference return of a random policy (default: D4RL's for a known environment).
    :param ref_max_score: Reference return of an expert policy (default: D4RL's for a known environment).
    :param force: Replace an existing dataset with the same id.
    :param chunk_steps: Number of transitions buffered in memory before they are written.
    :return: The new dataset.
    """
    check_env_id(env_id)
    check_new_dataset_id(dataset_id, force)
    policies = [policy] if isinstance(policy, str | Path) else list(policy)
    if size < len(policies) or n_envs < 1:
        raise ValueError(
            f"size={size} and n_envs={n_envs}: need at least one transition per policy "
            f"({len(policies)}) and one environment."
        )
    if chunk_steps < 1:
        raise ValueError(f"chunk_steps={chunk_steps} must be at least 1 (transitions buffered before a write).")
    models = [load_policy(p, env_id) for p in policies]
    ref_min, ref_max, ref_source = env_reference_scores(env_id, ref_min_score, ref_max_score)
    names = [str(p) for p in policies]
    provenance = {
        "procedure": "collect",
        "policies": names,
        "size": size,
        "n_envs": n_envs,
        "seed": seed,
        "deterministic": deterministic,
        "ref_scores": ref_source,
    }
    description = (
        f"{size} transitions of {env_id} from {', '.join(names)} "
        f"({'deterministic' if deterministic else 'sampled'} actions, seed {seed}); reference scores: {ref_source}."
    )
    with staged_dataset(dataset_id, force) as stage:  # written aside, published by writer.close() once complete
        writer = DatasetWriter(
            stage,
            env_id,
            provenance,
            description,
            algorithm_name="random" if names == ["random"] else "SB3 SAC",
            ref_min_score=ref_min,
            ref_max_score=ref_max,
            chunk_steps=chunk_steps,
        )
        envs = make_collection_envs(env_id, n_envs)
        set_random_seed(seed)
        try:
            for k, model in enumerate(models):
                share = size // len(models) + (k < size % len(models))
                for episode in rollout(envs, model, share, seed=seed + k * n_envs, deterministic=deterministic):
                    writer.add(episode)
        finally:
            envs.close()
        return writer.close(expected_steps=size)


def take_transitions(dataset: MinariDataset, n_transitions: int, seed: int = 0) -> Iterator[EpisodeBuffer]:
    """
    Draw whole episodes of a dataset in a random order until exactly ``n_transitions`` transitions are drawn.

    The last episode drawn is cut to fit, with ``truncation=True`` on its new last step.

    :param dataset: Source dataset.
    :param n_transitions: Number of transitions, at most ``dataset.total_steps``.
    :param seed: Seed of the episode order.
    :return: An iterator over the episodes.
    """
    order = np.random.default_rng(seed).permutation(dataset.episode_indices)
    left = n_transitions
    for episode in dataset.iterate_episodes(order):
        n = min(len(episode), left)
        truncations = np.array(episode.truncations[:n])
        truncations[-1] |= n < len(episode)
        yield EpisodeBuffer(
            observations=episode.observations[: n + 1],
            actions=episode.actions[:n],
            rewards=episode.rewards[:n],
            terminations=episode.terminations[:n],
            truncations=truncations,
        )
        left -= n
        if left == 0:
            return


def _source_writer(
    sources: Sequence[MinariDataset], stage: StagedDataset, provenance: dict[str, Any], description: str
) -> DatasetWriter:
    """A writer of a dataset made from others, with the first one's environment and reference scores."""
    metadata = sources[0].storage.metadata
    return DatasetWriter(
        stage,
        sources[0].env_spec.id,
        provenance={**provenance, "sources": [source.id for source in sources]},
        description=description,
        algorithm_name=provenance["procedure"],
        ref_min_score=metadata.get("ref_min_score"),
        ref_max_score=metadata.get("ref_max_score"),
    )


def mix(
    expert_id: str,
    random_id: str,
    dataset_id: str,
    random_ratio: float = 0.7,
    size: int = 1_000_000,
    seed: int = 0,
    force: bool = False,
) -> MinariDataset:
    """
    Mix two datasets (the paper's expert and random mixes) with an exact proportion of transitions.

    ``round(random_ratio * size)`` transitions are drawn from the random dataset and the rest from the expert
    dataset (see :func:`take_transitions`); the random episodes come first. The reference scores are the expert
    dataset's.

    :param expert_id: Id of the expert dataset.
    :param random_id: Id of the random dataset.
    :param dataset_id: Id of the new dataset.
    :param random_ratio: Proportion of transitions from the random dataset, in [0, 1].
    :param size: Number of transitions.
    :param seed: Seed of the episode draws.
    :param force: Replace an existing dataset with the same id.
    :return: The new dataset.
    """
    if not 0.0 <= random_ratio <= 1.0:
        raise ValueError(
            f"random_ratio={random_ratio} is outside [0, 1]: give the proportion of transitions drawn from the "
            "random dataset, e.g. --random-ratio 0.7."
        )
    check_new_dataset_id(dataset_id, force, [expert_id, random_id])
    expert, random = resolve_dataset(expert_id, download=False), resolve_dataset(random_id, download=False)
    n_random = round(random_ratio * size)
    for source, n in ((random, n_random), (expert, size - n_random)):
        if n > source.total_steps:
            raise ValueError(
                f"A mix of {size} transitions with random_ratio={random_ratio} needs {n} transitions of "
                f"{source.id}, which has {source.total_steps}: lower --size or collect a larger dataset."
            )
    if expert.observation_space != random.observation_space or expert.action_space != random.action_space:
        raise ValueError(f"{expert_id} and {random_id} have different spaces: mix datasets of the same environment.")
    with staged_dataset(dataset_id, force, [expert_id, random_id]) as stage:
        writer = _source_writer(
            [expert, random],
            stage,
            {"procedure": "mix", "random_ratio": random_ratio, "size": size, "n_random": n_random, "seed": seed},
            f"{size} transitions: {n_random} from {random_id} (ratio {random_ratio}) and {size - n_random} from "
            f"{expert_id}, whole episodes drawn with seed {seed}.",
        )
        for episode in take_transitions(random, n_random, seed):
            writer.add(episode)
        for episode in take_transitions(expert, size - n_random, seed):
            writer.add(episode)
        return writer.close(expected_steps=size)


def subset(source_id: str, dataset_id: str, size: int = 200_000, seed: int = 0, force: bool = False) -> MinariDataset:
    """
    Write a random subset of a dataset's episodes with exactly ``size`` transitions (see :func:`take_transitions`).

    :param source_id: Id of the source dataset.
    :param dataset_id: Id of the new dataset.
    :param size: Number of transitions, at most the source's.
    :param seed: Seed of the episode draws.
    :param force: Replace an existing dataset with the same id.
    :return: The new dataset.
    """
    check_new_dataset_id(dataset_id, force, [source_id])
    source = resolve_dataset(source_id, download=False)
    if not 0 < size <= source.total_steps:
        raise ValueError(
            f"size={size} must be positive and at most the {source.total_steps} transitions of {source_id}: "
            "lower --size or collect a larger dataset."
        )
    with staged_dataset(dataset_id, force, [source_id]) as stage:
        writer = _source_writer(
            [source],
            stage,
            {"procedure": "subset", "size": size, "seed": seed},
            f"{size} transitions of {source_id}, whole episodes drawn with seed {seed}.",
        )
        for episode in take_transitions(source, size, seed):
            writer.add(episode)
        return writer.close(expected_steps=size)


def combine(source_ids: Sequence[str], dataset_id: str, force: bool = False) -> MinariDataset:
    """
    Concatenate datasets of one environment (e.g. medium-expert = medium + expert) with :func:`minari.combine_datasets`.

    The reference scores are the first source's.

    :param source_ids: Ids of the datasets, in order.
    :param dataset_id: Id of the new dataset.
    :param force: Replace an existing dataset with the same id.
    :return: The new dataset.
    """
    check_new_dataset_id(dataset_id, force, source_ids)
    sources = [resolve_dataset(source_id, download=False) for source_id in source_ids]
    env_spec = validate_datasets_to_combine(sources)  # what minari.combine_datasets checks
    metadata = sources[0].storage.metadata
    with staged_dataset(dataset_id, force, source_ids) as stage:
        # minari.combine_datasets, written in the staging folder instead of at the id's place
        storage = MinariStorage.new(
            stage.data_path,
            observation_space=sources[0].observation_space,
            action_space=sources[0].action_space,
            env_spec=env_spec,
            data_format=sources[0].storage.FORMAT,
        )
        storage.update_metadata(
            {
                "dataset_id": dataset_id,
                "combined_datasets": list(source_ids),
                "minari_version": minari.__version__,
                "ref_min_score": metadata.get("ref_min_score"),
                "ref_max_score": metadata.get("ref_max_score"),
                "description": f"Concatenation of {', '.join(source_ids)}.",
                "provenance": {"procedure": "combine", "sources": list(source_ids)},
            }
        )
        for source in sources:
            storage.update_from_storage(source.storage)
        return stage.publish(expected_steps=sum(source.storage.total_steps for source in sources))


def replay_buffer_episodes(buffer: ReplayBuffer) -> Iterator[EpisodeBuffer]:
    """
    Split the transitions of an SB3 replay buffer (one environment, not memory-optimised) into episodes.

    The transitions are taken in insertion order (``pos`` first once the buffer is full); an episode still running
    at the end is yielded with ``truncation=True`` on its last step.

    :param buffer: The replay buffer, e.g. from ``load_from_pkl(<prefix>-<steps>-replay_buffer.pkl)``.
    :return: An iterator over the episodes.
    """
    if buffer.n_envs != 1 or buffer.optimize_memory_usage:
        raise ValueError("Only a replay buffer of one environment without optimize_memory_usage can be split.")
    order = np.arange(buffer.size())
    if buffer.full:
        order = (order + buffer.pos) % buffer.buffer_size
    dones = buffer.dones[order, 0].astype(bool)
    timeouts = buffer.timeouts[order, 0].astype(bool)
    ends = np.flatnonzero(dones)
    starts = np.concatenate([[0], ends + 1])
    stops = np.concatenate([ends + 1, [len(order)]])
    for start, stop in zip(starts, stops, strict=True):
        if start == stop:
            continue
        steps = order[start:stop]
        truncations = timeouts[start:stop].copy()
        truncations[-1] |= not dones[stop - 1]
        yield EpisodeBuffer(
            observations=np.concatenate([buffer.observations[steps, 0], buffer.next_observations[steps[-1:], 0]]),
            actions=buffer.actions[steps, 0],
            rewards=buffer.rewards[steps, 0].astype(np.float64),
            terminations=dones[start:stop] & ~timeouts[start:stop],
            truncations=truncations,
        )


def replay(
    buffer_path: str | Path,
    dataset_id: str,
    env_id: str = "Hopper-v5",
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    force: bool = False,
) -> MinariDataset:
    """
    Write the transitions of an SB3 replay buffer as a Minari dataset (D4RL's medium-replay).

    :param buffer_path: Path of a replay buffer saved by ``save_replay_buffer`` (:func:`train_behavior` with
        ``save_replay_buffer=True`` writes ``<prefix>-<steps>-replay_buffer.pkl`` at each checkpoint).
    :param dataset_id: Id of the new dataset.
    :param env_id: Gymnasium environment id the buffer was filled in.
    :param ref_min_score: Reference return of a random policy (default: D4RL's for a known environment).
    :param ref_max_score: Reference return of an expert policy (default: D4RL's for a known environment).
    :param force: Replace an existing dataset with the same id.
    :return: The new dataset.
    """
    check_env_id(env_id)
    check_new_dataset_id(dataset_id, force)
    ref_min, ref_max, ref_source = env_reference_scores(env_id, ref_min_score, ref_max_score)
    buffer = load_from_pkl(buffer_path)
    env = gym.make(env_id)
    if buffer.observation_space != env.observation_space or buffer.action_space != env.action_space:
        raise ValueError(
            f"Replay buffer {buffer_path} does not fit the spaces of {env_id}: give the env it was filled in (--env)."
        )
    with staged_dataset(dataset_id, force) as stage:
        writer = DatasetWriter(
            stage,
            env_id,
            provenance={"procedure": "replay", "replay_buffer": str(buffer_path), "ref_scores": ref_source},
            description=f"All {buffer.size()} transitions of the SB3 replay buffer {Path(buffer_path).name} "
            f"({env_id}).",
            algorithm_name="SB3 SAC",
            ref_min_score=ref_min,
            ref_max_score=ref_max,
        )
        for episode in replay_buffer_episodes(buffer):
            writer.add(episode)
        return writer.close(expected_steps=buffer.size())
