"""OfflineSAC: the offline base of every algorithm of the package (the dataset, its buffer, gradient-step learning)."""

from __future__ import annotations

import io
import pathlib
import time
from collections.abc import Iterable
from typing import Any, ClassVar, TypeVar

import torch as th
from gymnasium import spaces
from minari import MinariDataset
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim, is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import VecEnv, unwrap_vec_normalize

from sb3_dasp.common.atomic import atomic_save
from sb3_dasp.common.buffers import OfflineReplayBuffer
from sb3_dasp.common.ensemble import DEFAULT_N_CRITICS
from sb3_dasp.common.policies import (
    SDE_REFUSAL,
    MlpPolicy,
    NormalizedFlattenExtractor,
    OfflineActor,
    OfflineSACPolicy,
)
from sb3_dasp.common.precision import check_device, check_precision, resolve_precision
from sb3_dasp.common.saving import read_saved_data, saved_zip_path
from sb3_dasp.common.settings import (
    BUILT_SETTINGS,
    check_load_settings,
    check_offline_callbacks,
    unknown_settings_message,
)
from sb3_dasp.common.torch_utils import random_states, set_random_states
from sb3_dasp.common.validation import (
    check_bool,
    check_ent_coef,
    check_kwargs,
    check_number,
    check_target_entropy,
)
from sb3_dasp.datasets.loading import (
    check_env_id_matches,
    check_env_ids,
    check_env_matches,
    check_spaces,
    dataset_env_id,
    recover_env,
    resolve_dataset,
)

SelfOfflineSAC = TypeVar("SelfOfflineSAC", bound="OfflineSAC")

#: Gradient steps between two checks for non-finite losses when ``learn()`` writes no logs.
FINITE_CHECK_INTERVAL = 1000


class NonFiniteTrainingError(ValueError):
    """Training produced a NaN or infinite loss or statistic: a hyperparameter or the data's scale does not suit
    the run. A ``ValueError``, as the one SB3's SAC raises when its actor's outputs turn NaN, so that rl-zoo3's
    ``-optimize`` prunes such a trial and goes on."""


class OfflineSAC(SAC):
    """
    The offline base of the package's algorithms: a subclass of SB3's ``SAC`` trained on a Minari dataset.

    ``learn(total_timesteps)`` runs that many gradient steps on the dataset and never steps the environment, which
    serves for the spaces and for evaluation. Subclasses define ``train()``.

    :param policy: the policy model (``"MlpPolicy"`` or an :class:`~sb3_dasp.common.policies.OfflineSACPolicy`
        subclass)
    :param env: the environment, for evaluation and spaces; None recovers it from the dataset
    :param dataset: a Minari dataset id, a ``MinariDataset``, or None (when loading)
    :param learning_rate: learning rate of actor, critics and entropy coefficient (a constant or a schedule of
        the remaining progress)
    :param batch_size: minibatch size of each gradient step
    :param tau: soft update coefficient of the target critics, in (0, 1]
    :param gamma: discount factor, in [0, 1]
    :param ent_coef: entropy coefficient, or ``"auto"`` (``"auto_0.1"``: learned from 0.1) to learn it as in SAC
    :param target_update_interval: gradient steps between target updates
    :param target_entropy: target entropy when learning ``ent_coef`` (``"auto"``: ``-dim(A)``)
    :param n_critics: number of critics in the ensemble
    :param normalize_observations: normalise observations of actor and critics with the dataset's mean and std
        (saved with the model, applied to raw env observations at prediction)
    :param precision: ``"auto"`` (bf16 where it is fast: AMX CPUs and bf16 GPUs; fp32 elsewhere), ``"fp32"`` or
        ``"bf16"`` (bf16 matmuls; fp32 weights, optimiser state, output layers, targets and losses)
    :param download: download a dataset id that is not stored locally from Minari's remote
    :param tensorboard_log: log location for tensorboard (None: no logging)
    :param policy_kwargs: additional arguments for the policy
    :param verbose: 0 no output, 1 info, 2 debug
    :param seed: seed of the pseudo random generators
    :param device: device (cpu, cuda, ...) of the networks; ``"auto"`` uses the GPU when there is one
    :param _init_setup_model: whether to build the networks at creation
    :param unknown: refused, with the setting meant when the name is a typo; SB3 SAC's online-only settings
        (:data:`~sb3_dasp.common.settings.ONLINE_ONLY_KEYS`) have no meaning offline
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    policy: OfflineSACPolicy
    actor: OfflineActor
    replay_buffer: OfflineReplayBuffer | None
    target_entropy: float  # SAC's _setup_model turns "auto" into -dim(A)

    def __init__(
        self,
        policy: str | type[OfflineSACPolicy] = "MlpPolicy",
        env: GymEnv | str | None = None,
        dataset: str | MinariDataset | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        n_critics: int = DEFAULT_N_CRITICS,
        normalize_observations: bool = False,
        precision: str = "auto",
        download: bool = True,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
        **unknown: Any,
    ):
        if unknown:
            raise TypeError(unknown_settings_message(type(self), OfflineSAC, unknown, f"{type(self).__name__}()"))
        self._check_policy_class(policy)
        if not callable(learning_rate):
            check_number("learning_rate", learning_rate, 0.0, low_open=True)
        check_number("batch_size", batch_size, 1, integer=True)
        check_number("tau", tau, 0.0, 1.0, low_open=True)
        check_number("gamma", gamma, 0.0, 1.0)
        check_ent_coef(ent_coef)
        check_number("target_update_interval", target_update_interval, 1, integer=True)
        check_target_entropy(target_entropy)
        check_number("verbose", verbose, 0, integer=True)
        check_number("n_critics", n_critics, 1, integer=True)
        check_bool("normalize_observations", normalize_observations)
        check_bool("download", download)
        if seed is not None:
            check_number("seed", seed, 0, 2**32 - 1, integer=True)
        check_precision(precision)
        check_device(device)
        check_kwargs("policy_kwargs", policy_kwargs)
        policy_kwargs = dict(policy_kwargs or {})
        if policy_kwargs.setdefault("n_critics", n_critics) != n_critics:
            raise ValueError(
                f"n_critics={n_critics} (the constructor's argument, {DEFAULT_N_CRITICS} unless given) disagrees with "
                f"policy_kwargs['n_critics']={policy_kwargs['n_critics']}: pass n_critics={policy_kwargs['n_critics']} "
                "to the constructor, not in policy_kwargs"
            )
        name = type(self).__name__
        if policy_kwargs.get("use_sde"):  # SB3 would set it back to False without a word
            raise ValueError(f"policy_kwargs['use_sde']={policy_kwargs['use_sde']!r}: {SDE_REFUSAL.format(name=name)}")
        extractor = policy_kwargs.get("features_extractor_class", NormalizedFlattenExtractor)
        if not (isinstance(extractor, type) and issubclass(extractor, BaseFeaturesExtractor)):
            raise ValueError(
                f"policy_kwargs['features_extractor_class']={extractor!r} must be a class of SB3's "
                "BaseFeaturesExtractor (the class itself, not an instance)"
            )
        if normalize_observations and not issubclass(extractor, NormalizedFlattenExtractor):
            raise ValueError(
                f"normalize_observations=True with policy_kwargs['features_extractor_class']={extractor.__name__}: "
                f"only a {NormalizedFlattenExtractor.__name__} (or a subclass) normalises; drop one of the two"
            )
        if env is None and dataset is None and _init_setup_model:
            raise ValueError(
                f"{type(self).__name__} got neither env nor dataset: pass dataset=... (a Minari dataset id or object), "
                "or env=... and call set_dataset before learn"
            )
        self._check_env(env)
        self._dataset = None if dataset is None else resolve_dataset(dataset, download=download)
        if self._dataset is not None:
            check_spaces(self._dataset)
            if env is None:
                env = recover_env(self._dataset)
                if env is None:
                    raise ValueError(f"Dataset {self._dataset.id!r} stores no environment spec: pass env=...")
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]  # None when loading: SB3 annotates no None here but accepts it
            learning_rate=learning_rate,
            buffer_size=1,  # SB3's online buffer is replaced by the offline one
            learning_starts=0,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.algorithm = type(self).__name__  # saved, so that load() can tell the algorithms' zips apart
        #: Id of the dataset the model was last trained on (saved; the data itself is not)
        self.dataset_id = None if self._dataset is None else self._dataset.id
        #: Id of the environment that dataset was collected in (saved: a loaded model's env is checked against it)
        self.dataset_env_id = None if self._dataset is None else dataset_env_id(self._dataset)
        self.n_critics = n_critics
        self.normalize_observations = normalize_observations
        self.precision = precision
        self._train_stats: dict[str, th.Tensor] = {}
        #: The random streams at the last save, set only while saving and in a loaded model (see :meth:`learn`)
        self._random_states: dict[str, Any] | None = None
        if self._dataset is not None:
            check_env_matches(self._dataset, self.observation_space, self.action_space)
            check_env_id_matches(self._dataset, self._env_id())
        if _init_setup_model:
            self._setup_model()

    def _check_policy_class(self, policy: Any) -> None:
        """Refuse a policy class the algorithm cannot train (SB3's own ``SACPolicy``, say): it would fail at the
        first gradient step, after the dataset was read.

        :param policy: the policy passed to the constructor (a name is checked when SB3 resolves it)
        """
        base = self.policy_aliases["MlpPolicy"]
        if not isinstance(policy, str) and not (isinstance(policy, type) and issubclass(policy, base)):
            raise ValueError(
                f"policy={policy!r} must be 'MlpPolicy' or a subclass of {type(self).__name__}'s policy "
                f"{base.__module__}.{base.__name__} (the class itself, not an instance)"
            )

    def _check_env(self, env: GymEnv | str | None) -> None:
        """Refuse an env that offline training cannot use as given: a non-Box action or observation space, several
        envs, or VecNormalize, whose statistics would never be updated since the env is never stepped.

        :param env: the env passed to the constructor, ``load`` or ``set_env``
        """
        name = type(self).__name__
        if isinstance(env, str) and env.count("/") == 2:  # a gymnasium id has at most a namespace before one "/"
            raise ValueError(
                f"env={env!r} looks like a Minari dataset id, not a gymnasium one: pass it as dataset={env!r} "
                "(the env then comes from the data)"
            )
        if env is None or isinstance(env, str):
            return
        if not isinstance(env.action_space, spaces.Box):
            raise ValueError(f"{name} needs a continuous Box action space, the env has {env.action_space}")
        if not isinstance(env.observation_space, spaces.Box):  # SB3 would point to a MultiInputPolicy it has not
            raise ValueError(
                f"{name}'s MlpPolicy needs a Box observation space, the env has {env.observation_space}: flatten it "
                "(gymnasium's FlattenObservation), and collect its dataset so"
            )
        if isinstance(env, VecEnv) and env.num_envs != 1:
            raise ValueError(
                f"{name} trains offline and never steps its env, which serves for the spaces and callbacks: pass one "
                f"env, not {env.num_envs} (evaluate on several with EvalCallback's own eval_env)"
            )
        if isinstance(env, VecEnv) and unwrap_vec_normalize(env) is not None:
            raise ValueError(
                f"{name} never steps its env, so VecNormalize statistics would never be updated: pass the env "
                "without VecNormalize and use normalize_observations=True (the dataset's statistics)"
            )

    def _env_id(self, env: GymEnv | None = None) -> str | None:
        """The id of an env (None without an env, or for an env made without an id).

        :param env: the env (None: the model's)
        :return: its id
        """
        env = self.env if env is None else env
        if env is None:
            return None
        spec = env.get_attr("spec", [0])[0] if isinstance(env, VecEnv) else getattr(env, "spec", None)
        return None if spec is None else spec.id

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """Set the env (the spaces are checked against the model's, as in SB3, and the env's id against the dataset's,
        when the model has its dataset); one env, without VecNormalize.

        :param env: the environment
        :param force_reset: reset the env before training
        """
        self._check_env(env)
        check_env_ids(self._env_id(env), self.dataset_env_id, self.dataset_id)
        super().set_env(env, force_reset)

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Refused: the model trains on a dataset, which is saved by its id (``dataset_id``), not pickled.

        :param path: unused
        """
        raise NotImplementedError(
            f"{type(self).__name__} trains on a Minari dataset, not a replay buffer: the zip records its id "
            f"({self.dataset_id!r}); load the model with dataset=... to train on it again"
        )

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """Refused: the model trains on a Minari dataset, with that dataset's checks and statistics.

        :param path: unused
        :param truncate_last_traj: unused
        """
        raise NotImplementedError(
            f"{type(self).__name__} trains on a Minari dataset, not a replay buffer: make one of the buffer with "
            "`python -m sb3_dasp.datasets replay` (or sb3_dasp.datasets.replay) and pass it to set_dataset()"
        )

    def set_random_seed(self, seed: int | None = None) -> None:
        """Seed the random streams (SB3's ``set_random_seed``); after ``load``, a continued ``learn`` then draws
        from this seed instead of the streams saved in the zip.

        :param seed: the seed (None: no seeding, and a loaded model keeps the zip's streams)
        """
        super().set_random_seed(seed)
        if seed is not None:
            self._random_states = None

    def _get_policy_from_name(self, policy_name: str) -> type[BasePolicy]:
        if policy_name not in self.policy_aliases:
            raise ValueError(
                f"Policy {policy_name!r} unknown: {type(self).__name__} has {', '.join(self.policy_aliases)} (flat "
                "Box observations; flatten Dict or image observations before collecting the dataset)"
            )
        return self.policy_aliases[policy_name]

    @property
    def resolved_precision(self) -> str:
        """The precision training runs in, ``"bf16"`` or ``"fp32"``: ``precision`` with ``"auto"`` resolved for
        this device."""
        return self._precision

    def _check_observation_space(self, space: spaces.Space) -> None:
        """Refuse observations this algorithm's terms cannot take, before anything is built (the base takes any Box
        observations :func:`~sb3_dasp.datasets.loading.check_spaces` allows).

        :param space: the model's observation space
        """

    def _setup_model(self) -> None:
        self._check_observation_space(self.observation_space)
        saved_states = getattr(self, "_random_states", None)  # a loaded model's: SB3's _setup_model seeds anew
        if self.target_entropy == "auto":  # SAC's reads self.env's action space, and a loaded model may have no env
            self.target_entropy = -float(get_action_dim(self.action_space))
        super()._setup_model()
        self._random_states = saved_states
        self._precision = resolve_precision(self.precision, self.device)
        self.replay_buffer = None
        if self._dataset is not None:
            self._fill_buffer(self._dataset)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_dataset", "_train_stats"]

    def _fill_buffer(self, dataset: MinariDataset) -> None:
        """Load the dataset into the offline buffer (a refused one leaves the buffer as it was); a model that has
        made no gradient step yet also takes its normalisation statistics (a trained one keeps those its networks
        learned with, however its step count was reset since)."""
        buffer = OfflineReplayBuffer.from_dataset(dataset, device=self.device)  # refuses empty or non-finite data
        if self.batch_size > buffer.size():
            raise ValueError(
                f"batch_size={self.batch_size} is larger than dataset {dataset.id!r} "
                f"({buffer.size()} transitions): pass a smaller batch_size"
            )
        self.replay_buffer = buffer
        if self.normalize_observations and self._n_updates == 0:
            # the extractor normalises what SB3's preprocessing gives it: images divided by 255 (normalize_images)
            image = is_image_space(self.observation_space) and self.policy.normalize_images
            self.policy.set_observation_stats(*self.replay_buffer.observation_stats(scale=1 / 255 if image else 1.0))

    def set_dataset(self, dataset: str | MinariDataset, download: bool = True) -> None:
        """Train on this dataset (to continue training a loaded model, say). A dataset it refuses leaves the model
        as it was.

        :param dataset: a Minari dataset id or a ``MinariDataset``
        :param download: download the id when it is not stored locally
        """
        check_bool("download", download)
        resolved = resolve_dataset(dataset, download=download)
        check_spaces(resolved)
        check_env_matches(resolved, self.observation_space, self.action_space)
        check_env_id_matches(resolved, self._env_id())
        env = recover_env(resolved) if self.env is None else None  # before the buffer: a failure changes nothing
        try:
            self._fill_buffer(resolved)
        except BaseException:
            if env is not None:
                env.close()
            raise
        self._dataset = resolved
        self.dataset_id, self.dataset_env_id = resolved.id, dataset_env_id(resolved)
        if env is not None:  # the dataset's own environment
            self.set_env(env)

    @classmethod
    def load(
        cls: type[SelfOfflineSAC],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        dataset: str | MinariDataset | None = None,
        download: bool = True,
        **kwargs: Any,
    ) -> SelfOfflineSAC:
        """Load a saved model; with ``dataset`` it can continue training on it.

        :param path: path of the saved zip
        :param env: environment (optional: the saved spaces are checked against it)
        :param device: device to load the networks on
        :param custom_objects: objects to replace on load (see SB3's ``BaseAlgorithm.load``)
        :param print_system_info: print the system info of the saving and the loading machine
        :param force_reset: reset the env before training
        :param dataset: a Minari dataset id or ``MinariDataset`` to continue training on (None: predict only)
        :param download: download a dataset id that is not stored locally
        :param kwargs: settings to change on load, checked as the constructor checks them (not those of
            :data:`~sb3_dasp.common.settings.BUILT_SETTINGS`, which the saved networks fix); a ``seed`` seeds the
            random streams a continued ``learn`` draws from, instead of the zip's
        :return: the model
        """
        check_device(device)
        check_bool("download", download)
        check_bool("print_system_info", print_system_info)
        check_bool("force_reset", force_reset)
        saved = cls._check_zip(path)
        for name in BUILT_SETTINGS:
            if saved is not None and name in kwargs and name in saved and kwargs[name] != saved[name]:
                raise ValueError(
                    f"{name}={kwargs[name]!r}: the saved model was built with {name}={saved[name]!r}, which its "
                    f"networks keep; drop {name} to load it (or train a new model)"
                )
        if saved is not None and "ent_coef" in kwargs:
            _check_ent_coef_on_load(saved.get("ent_coef"), kwargs["ent_coef"])
        replaced = set(custom_objects or {})  # objects put in place of saved ones (rl-zoo3's learning_rate=0.0)
        if kwargs and saved is not None:  # before SB3 sets them up; its serialised objects (a schedule, ...) left out
            stored = {
                key: value
                for key, value in saved.items()
                if not (isinstance(value, dict) and ":serialized:" in value) and key not in replaced
            }
            check_load_settings(cls, OfflineSAC, stored, kwargs)
        model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        if kwargs:  # again on the loaded model, whose objects (the policy's settings, ...) are now loaded
            loaded = {key: value for key, value in vars(model).items() if key not in replaced and key not in kwargs}
            check_load_settings(cls, OfflineSAC, loaded, kwargs)
        if isinstance(kwargs.get("ent_coef"), (int, float)):  # SB3 loads the saved coefficient over the new one
            model.ent_coef_tensor = th.tensor(float(kwargs["ent_coef"]), device=model.device)
        if kwargs.get("seed") is not None:  # a seed asked for replaces the zip's streams, as set_random_seed does
            model.set_random_seed(kwargs["seed"])
        if dataset is not None:
            model.set_dataset(dataset, download=download)
        else:  # the env against the saved dataset's environment (a zip older than dataset_env_id has none)
            check_env_ids(model._env_id(), model.dataset_env_id, model.dataset_id)
        return model

    @classmethod
    def _check_zip(cls, path: str | pathlib.Path | io.BufferedIOBase) -> dict[str, Any] | None:
        """Refuse a zip that is not a saved model of this algorithm, naming the file and what it holds.

        :param path: the zip, or a file object (one that cannot seek is left to SB3)
        :return: the zip's ``data`` (None for a file object that cannot seek)
        """
        if isinstance(path, io.IOBase) and not path.seekable():
            return None
        file = path if isinstance(path, io.IOBase) else saved_zip_path(path)
        data = read_saved_data(file)
        algorithm = data.get("algorithm")
        if algorithm != cls.__name__:
            found = f"a {algorithm} model" if isinstance(algorithm, str) else "not a model of sb3_dasp (an SB3 zip?)"
            hint = f"load it with {algorithm}.load" if isinstance(algorithm, str) else "load it with its own class"
            raise ValueError(f"{file} is {found}, not a {cls.__name__} model: {hint}")
        return data

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """Save the model as SB3 does, atomically: the zip is written aside and renamed over ``path`` when complete,
        so an interrupted or failed save leaves the previous file intact. A model whose parameters hold NaN or
        inf is refused. The zip also holds the random streams of this moment, which a continued :meth:`learn` of
        the loaded model draws from.

        :param path: where to save (``.zip`` is added to a path without suffix), or a file object
        :param exclude: attributes not to save, besides the default ones
        :param include: attributes to save that are excluded by default
        :raises NonFiniteTrainingError: when a parameter is not finite
        :raises sb3_dasp.common.atomic.AtomicWriteError: when the file cannot be written
        """
        bad = [name for name, value in self.policy.named_parameters() if not bool(th.isfinite(value).all())]
        if bad:
            raise NonFiniteTrainingError(
                f"Not saving {path}: the parameters {', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''} hold NaN or "
                "inf (training diverged; see the error learn() raised)"
            )
        pending = self._random_states  # a loaded model not trained since: the zip's streams are still its own
        self._random_states = random_states(self.device) if pending is None else pending
        try:
            atomic_save(path, lambda file: super(OfflineSAC, self).save(file, exclude, include), default_suffix="zip")
        finally:
            self._random_states = pending

    def learn(
        self: SelfOfflineSAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = 1000,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfOfflineSAC:
        """Train offline for ``total_timesteps`` gradient steps; the environment is never stepped.

        ``num_timesteps`` counts gradient steps, so schedules, callbacks (``EvalCallback``,
        ``CheckpointCallback``, ...), the progress bar and the logger work as with online SAC. A callback's
        ``on_step`` runs after each gradient step; there are no rollouts, so ``on_rollout_start`` and
        ``on_rollout_end`` are never called and the callback's locals hold no ``dones`` or ``infos``: callbacks that
        count episodes (``StopTrainingOnMaxEpisodes``) and ``CheckpointCallback(save_replay_buffer=True)`` are
        refused before the first step. ``time/fps`` counts the gradient steps
        from the first one, after the DASP model's pretraining.

        A saved model holds the random streams of the moment it was saved (torch's and NumPy's). A loaded one that
        continues (``reset_num_timesteps=False``) draws from them again, so a run saved by a callback, stopped and
        continued gives the same parameters as the same run left alone, on the same machine.

        :param total_timesteps: number of gradient steps (0: only what comes before them, the DASP model's
            pretraining)
        :param callback: callback(s) called after every gradient step
        :param log_interval: gradient steps between two logger dumps (None: no dumps)
        :param tb_log_name: name of the tensorboard run (None: the algorithm's class name)
        :param reset_num_timesteps: whether to reset the step counter (False continues a previous ``learn``)
        :param progress_bar: display a progress bar (tqdm and rich)
        :return: the trained model
        """
        if self.replay_buffer is None:
            name = type(self).__name__
            raise ValueError(
                f"This model has no dataset: pass dataset=... to {name}(...), {name}.load(...) or set_dataset()"
            )
        if log_interval is not None:
            check_number("log_interval", log_interval, 1, integer=True)  # None: no logger dumps
        check_number("total_timesteps", total_timesteps, 0)
        if total_timesteps != int(total_timesteps):  # 1e6 is a budget, 2.5 is not
            raise ValueError(f"total_timesteps={total_timesteps!r} must be a whole number of gradient steps")
        total_timesteps = int(total_timesteps)
        check_bool("reset_num_timesteps", reset_num_timesteps)  # "False" would count as true and restart the count
        check_bool("progress_bar", progress_bar)
        # before _setup_learn resets the step count, so that a refused call leaves the model as it was
        check_offline_callbacks(callback, type(self).__name__, 0 if reset_num_timesteps else self.num_timesteps)
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name or type(self).__name__, progress_bar
        )
        if self._random_states is not None and not reset_num_timesteps:
            set_random_states(self._random_states)
        self._random_states = None  # only the first learn() after load() continues the saved streams
        callback.on_training_start(locals(), globals())
        self._before_training(progress_bar, log_interval)
        self.start_time = time.time_ns()  # time/fps counts the gradient steps, not what came before them
        check_interval = log_interval or FINITE_CHECK_INTERVAL
        while self.num_timesteps < total_timesteps:
            self.num_timesteps += 1
            # as SB3's off-policy loop: the progress after this step, so a schedule reaches its end at the last step
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            self.train(gradient_steps=1, batch_size=self.batch_size)
            if self.num_timesteps % check_interval == 0:
                self.check_finite()
            callback.update_locals(locals())
            if not callback.on_step():
                break
            if log_interval is not None and self.num_timesteps % log_interval == 0:
                self.dump_logs()
        self.check_finite()
        callback.on_training_end()
        return self

    def check_finite(self) -> None:
        """Raise if the last gradient step's losses or statistics hold a NaN or an infinity.

        ``learn()`` calls it at every logger interval (every :data:`FINITE_CHECK_INTERVAL` steps without logs) and
        before returning. The model is left as it is, and ``save()`` refuses a model whose parameters are not
        finite, so a diverged run never overwrites a good checkpoint.

        :raises NonFiniteTrainingError: naming the gradient step, the non-finite terms (in the order they are
            computed) and likely causes
        """
        if not self._train_stats:
            return
        names = list(self._train_stats)
        values = th.stack([value.detach().float().reshape(()) for value in self._train_stats.values()])
        finite = th.isfinite(values)
        if bool(finite.all()):
            return
        bad = ", ".join(f"train/{names[i]} = {values[i].item()}" for i in (~finite).nonzero().flatten().tolist())
        rewards = "" if self.replay_buffer is None else f" (the dataset's rewards reach {self._reward_scale():.3g})"
        raise NonFiniteTrainingError(
            f"Gradient step {self.num_timesteps}: {bad}. Likely causes: the reward scale{rewards}: rescale the "
            f"rewards; or a hyperparameter too large for it (learning_rate={self.learning_rate}, tau={self.tau}, "
            "or a term's weight or radius)"
        )

    def _reward_scale(self) -> float:
        """The largest absolute reward of the dataset."""
        assert self.replay_buffer is not None
        return float(abs(self.replay_buffer.rewards[: self.replay_buffer.size()]).max())

    def _before_training(self, progress_bar: bool, log_interval: int | None) -> None:
        """Work to do once at the start of ``learn()``, before the first gradient step (none here).

        :param progress_bar: whether ``learn()`` displays a progress bar
        :param log_interval: ``learn()``'s steps between logger dumps (None: no dumps)
        """

    def dump_logs(self) -> None:
        """Record the last gradient step's statistics (``train/...``), then write the logs."""
        for name, value in self._train_stats.items():
            self.logger.record(f"train/{name}", value.item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        super().dump_logs()

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        if self.env is None:
            raise ValueError(
                f"{type(self).__name__} needs an env for its callbacks and spaces: pass env=... or a dataset with "
                "an env spec"
            )
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)


def _check_ent_coef_on_load(saved: Any, new: Any) -> None:
    """Refuse an ``ent_coef`` that loading could not apply: a learned coefficient (``"auto"``, ``"auto_<init>"``)
    keeps the value the zip holds, so only a fixed one may be replaced by another number.

    :param saved: the zip's ``ent_coef``
    :param new: the one passed to ``load``
    :raises ValueError: naming both, for a change between learned and fixed or of a learned one's initial value
    """
    learned, learns = isinstance(saved, str), isinstance(new, str)
    if learned and new != saved:
        raise ValueError(
            f"ent_coef={new!r}: the saved model learns its entropy coefficient (ent_coef={saved!r}), whose learned "
            "value and optimizer are in the zip and are loaded; drop ent_coef to go on learning it, or train a new "
            "model to fix it"
        )
    if learns and not learned:
        raise ValueError(
            f"ent_coef={new!r}: the saved model has a fixed entropy coefficient ({saved!r}), with no learned "
            "coefficient or optimizer in the zip; pass a number to change it, or train a new model to learn it"
        )
