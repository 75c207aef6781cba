"""DASP: offline SAC-N with Density-Aware Safety Perception (Algorithm 1 of the paper)."""

from __future__ import annotations

import io
import pathlib
from typing import Any, ClassVar, TypeVar

import torch as th
from gymnasium import spaces
from minari import MinariDataset
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import configure_logger, polyak_update
from tqdm.rich import tqdm

from sb3_dasp.buffers import OfflineReplayBuffer
from sb3_dasp.common import PRECISIONS, autocast, frozen, resolve_precision
from sb3_dasp.dasp.density import DASPLossTerms
from sb3_dasp.dasp.policies import DASPPolicy, MlpPolicy
from sb3_dasp.datasets.loading import check_env_matches, check_spaces, recover_env, resolve_dataset

SelfDASP = TypeVar("SelfDASP", bound="DASP")

#: Transitions scored to pick ``dasp_tau="auto"``.
TAU_SAMPLE_SIZE = 50_000


class DASP(SAC):
    """
    Density-Aware Safety Perception (Jiang et al., IJCAI 2025) on an offline N-critic pessimistic SAC (SAC-N).

    Training is fully offline: ``learn(total_timesteps)`` runs that many gradient steps on a Minari dataset and
    never steps the environment. First the DASP model (a variational dynamics-and-density model) is pretrained
    on the dataset; then each step updates N critics toward the min over their targets, and the actor maximises
    the min over critics plus ``dasp_alpha`` times the DASP score of its actions at noisy states, which favours
    actions whose predicted consequences lie where the data is. With ``dasp_alpha=0`` this is SAC-N.

    :param policy: the policy model (``"MlpPolicy"`` or a :class:`DASPPolicy` subclass)
    :param env: the environment, for evaluation and spaces; None recovers it from the dataset
    :param dataset: a Minari dataset id, a ``MinariDataset``, or None (when loading)
    :param learning_rate: learning rate of actor, critics and entropy coefficient (a constant or a schedule of
        the remaining progress)
    :param batch_size: minibatch size of each gradient step
    :param tau: soft update coefficient of the target critics
    :param gamma: discount factor
    :param ent_coef: entropy coefficient, or ``"auto"`` (``"auto_0.1"``: learned from 0.1) to learn it as in SAC
    :param target_update_interval: gradient steps between target updates
    :param target_entropy: target entropy when learning ``ent_coef`` (``"auto"``: ``-dim(A)``)
    :param n_critics: number of critics in the ensemble (the paper uses 10)
    :param dasp_alpha: weight of the DASP term in the actor loss (0 turns DASP off: SAC-N)
    :param state_noise: std of the Gaussian noise added to dataset states to make the OOD states ``s_hat``
        (raw state units)
    :param dasp_tau: threshold of the score clip f_tau, in nats per state dimension; ``"auto"`` uses the
        median DASP loss of the pretrained model on the dataset's transitions (with predicted next states)
    :param dasp_pretrain_steps: gradient steps of DASP model pretraining, run once at the start of the first
        ``learn()`` (skipped when the model is already trained)
    :param dasp_finetune: keep training the DASP model on each batch during RL (the authors' code); by default it
        is frozen after pretraining
    :param dasp_critic_lambda: weight of the authors' critic term, which pulls ``Q(s_hat, a)`` toward
        ``Q(s, a) - lambda * R(s_hat, a)`` (0: off, the paper's method)
    :param normalize_observations: normalise observations of actor and critics with the dataset's mean and std
        (saved with the model, applied to raw env observations at prediction)
    :param precision: ``"auto"`` (bf16 where it is fast: AMX CPUs and bf16 GPUs; fp32 elsewhere), ``"fp32"`` or
        ``"bf16"`` (bf16 matmuls; fp32 weights, optimiser state, output layers, targets and losses). bf16 learns
        as fp32 does on the same data and seeds (``benchmarks/RESULTS.md``); pass ``"fp32"`` for results that do
        not depend on the hardware
    :param download: download a dataset id that is not stored locally from Minari's remote
    :param stats_window_size: window size of the rollout logging
    :param tensorboard_log: log location for tensorboard (None: no logging)
    :param policy_kwargs: additional arguments for the policy
    :param verbose: 0 no output, 1 info (logger and pretraining), 2 debug
    :param seed: seed of the pseudo random generators
    :param device: device (cpu, cuda, ...) of the networks; ``"auto"`` uses the GPU when there is one
    :param _init_setup_model: whether to build the networks at creation
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    policy: DASPPolicy
    replay_buffer: OfflineReplayBuffer | None  # type: ignore[assignment]

    def __init__(
        self,
        policy: str | type[DASPPolicy] = "MlpPolicy",
        env: GymEnv | str | None = None,
        dataset: str | MinariDataset | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        n_critics: int = 10,
        dasp_alpha: float = 0.1,
        state_noise: float = 0.005,
        dasp_tau: float | str = "auto",
        dasp_pretrain_steps: int = 100_000,
        dasp_finetune: bool = False,
        dasp_critic_lambda: float = 0.0,
        normalize_observations: bool = False,
        precision: str = "auto",
        download: bool = True,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        for name, value in (
            ("dasp_alpha", dasp_alpha),
            ("state_noise", state_noise),
            ("dasp_critic_lambda", dasp_critic_lambda),
            ("dasp_pretrain_steps", dasp_pretrain_steps),
        ):
            if value < 0:
                raise ValueError(f"{name}={value} must be >= 0")
        if precision not in PRECISIONS:
            raise ValueError(f"precision={precision!r} is not one of {PRECISIONS}")
        if not (dasp_tau == "auto" or isinstance(dasp_tau, (int, float))):
            raise ValueError(f"dasp_tau={dasp_tau!r} must be a number (nats per state dimension) or 'auto'")
        policy_kwargs = dict(policy_kwargs or {})
        if policy_kwargs.setdefault("n_critics", n_critics) != n_critics:
            raise ValueError(
                f"n_critics={n_critics} disagrees with policy_kwargs['n_critics']="
                f"{policy_kwargs['n_critics']}: pass it once"
            )
        if env is not None and not isinstance(env, str) and not isinstance(env.action_space, spaces.Box):
            raise ValueError(f"DASP needs a continuous Box action space, the env has {env.action_space}")
        self._dataset = None if dataset is None else resolve_dataset(dataset, download=download)
        if self._dataset is not None:
            check_spaces(self._dataset)
            if env is None:
                env = recover_env(self._dataset)
                if env is None:
                    raise ValueError(f"Dataset {self._dataset.id!r} stores no environment spec: pass env=...")
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            buffer_size=1,  # SB3's online buffer is replaced by the offline one
            learning_starts=0,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.n_critics = n_critics
        self.dasp_alpha = dasp_alpha
        self.state_noise = state_noise
        self.dasp_tau = dasp_tau
        self.dasp_pretrain_steps = dasp_pretrain_steps
        self.dasp_finetune = dasp_finetune
        self.dasp_critic_lambda = dasp_critic_lambda
        self.normalize_observations = normalize_observations
        self.precision = precision
        self._train_stats: dict[str, th.Tensor] = {}
        if self._dataset is not None:
            check_env_matches(self._dataset, self.observation_space, self.action_space)
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        super()._setup_model()
        self._precision = resolve_precision(self.precision, self.device)
        self.replay_buffer = None
        if self._dataset is not None:
            self._fill_buffer(self._dataset)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_dataset", "_train_stats"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "policy.dasp_model.optimizer"], variables

    @property
    def uses_dasp(self) -> bool:
        """Whether training uses the DASP model (in the actor loss or the authors' critic term)."""
        return self.dasp_alpha > 0 or self.dasp_critic_lambda > 0

    def _fill_buffer(self, dataset: MinariDataset) -> None:
        """Load the dataset into the offline buffer; a fresh model also takes its normalisation statistics."""
        self.replay_buffer = OfflineReplayBuffer.from_dataset(dataset, device=self.device)
        mean, std = self.replay_buffer.observation_stats()
        if self.normalize_observations and self.num_timesteps == 0:
            self.policy.set_observation_stats(mean, std)
        if not self.policy.dasp_model.is_trained:
            self.policy.dasp_model.set_state_stats(th.as_tensor(mean), th.as_tensor(std))

    def set_dataset(self, dataset: str | MinariDataset, download: bool = True) -> None:
        """Train on this dataset (to continue training a loaded model, say).

        :param dataset: a Minari dataset id or a ``MinariDataset``
        :param download: download the id when it is not stored locally
        """
        resolved = resolve_dataset(dataset, download=download)
        check_spaces(resolved)
        check_env_matches(resolved, self.observation_space, self.action_space)
        if self.env is None:
            env = recover_env(resolved)
            if env is not None:
                self.set_env(env)
        self._dataset = resolved
        self._fill_buffer(resolved)

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfDASP],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        dataset: str | MinariDataset | None = None,
        **kwargs: Any,
    ) -> SelfDASP:
        """Load a saved model; with ``dataset`` it can continue training on it.

        :param path: path of the saved zip
        :param env: environment (optional: the saved spaces are checked against it)
        :param device: device to load the networks on
        :param custom_objects: objects to replace on load (see SB3's ``BaseAlgorithm.load``)
        :param print_system_info: print the system info of the saving and the loading machine
        :param force_reset: reset the env before training
        :param dataset: a Minari dataset id or ``MinariDataset`` to continue training on (None: predict only)
        :param kwargs: attributes to change on load
        :return: the model
        """
        model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        if dataset is not None:
            model.set_dataset(dataset)
        return model

    def learn(  # type: ignore[override]
        self: SelfDASP,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = 1000,
        tb_log_name: str = "DASP",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDASP:
        """Train offline for ``total_timesteps`` gradient steps; the environment is never stepped.

        ``num_timesteps`` counts gradient steps, so schedules, callbacks (``EvalCallback``,
        ``CheckpointCallback``, ...), the progress bar and the logger work as with online SAC. The DASP model is
        pretrained first when the method uses it and it is not trained yet.

        :param total_timesteps: number of gradient steps
        :param callback: callback(s) called after every gradient step
        :param log_interval: gradient steps between two logger dumps (None: no dumps)
        :param tb_log_name: name of the tensorboard run
        :param reset_num_timesteps: whether to reset the step counter (False continues a previous ``learn``)
        :param progress_bar: display a progress bar (tqdm and rich)
        :return: the trained model
        """
        if self.replay_buffer is None:
            raise ValueError(
                "This model has no dataset: pass dataset=... to DASP(...), DASP.load(...) or set_dataset()"
            )
        if log_interval is not None and log_interval < 1:
            raise ValueError(f"log_interval={log_interval} must be >= 1 (or None for no logger dumps)")
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        if self.uses_dasp and not self.policy.dasp_model.is_trained:
            self.pretrain_dasp(progress_bar=progress_bar)
        self.policy.dasp_model.requires_grad_(self.dasp_finetune)
        while self.num_timesteps < total_timesteps:
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            self.num_timesteps += 1
            self.train(gradient_steps=1, batch_size=self.batch_size)
            callback.update_locals(locals())
            if not callback.on_step():
                break
            if log_interval is not None and self.num_timesteps % log_interval == 0:
                self.dump_logs()
        callback.on_training_end()
        return self

    def pretrain_dasp(self, n_steps: int | None = None, progress_bar: bool = False, log_interval: int = 1000) -> None:
        """Pretrain the DASP model on the dataset (Algorithm 1, line 2), then set its score threshold tau.

        :param n_steps: gradient steps (None: ``dasp_pretrain_steps``)
        :param progress_bar: display a progress bar
        :param log_interval: steps between logger records of the loss terms (``dasp/...``)
        """
        if self.replay_buffer is None:
            raise ValueError("This model has no dataset: pass dataset=... to DASP(...) or set_dataset()")
        n_steps = self.dasp_pretrain_steps if n_steps is None else n_steps
        if not hasattr(self, "_logger"):  # called on its own, before any learn()
            self.set_logger(configure_logger(self.verbose, self.tensorboard_log, "DASP_pretrain"))
        model = self.policy.dasp_model
        model.requires_grad_(True)
        model.train()
        for step in tqdm(range(n_steps), desc="DASP pretraining", disable=not progress_bar):
            terms = self._dasp_update()
            if (step + 1) % log_interval == 0 or step + 1 == n_steps:
                for name, value in terms._asdict().items():
                    if name != "dynamics" or model.forward_model == "residual":
                        self.logger.record(f"dasp/{name}", value.mean().item())
                self.logger.record("dasp/loss", terms.total.mean().item())
                self.logger.record("dasp/pretrain_steps", int(model.n_updates.item()))
                self.logger.dump(step=step + 1)
        self._set_dasp_tau()

    def _dasp_update(self) -> DASPLossTerms:
        """One gradient step of the DASP model on a dataset batch; returns the (detached) loss terms."""
        assert self.replay_buffer is not None
        model = self.policy.dasp_model
        data = self.replay_buffer.sample(self.batch_size)
        with autocast(self._precision, self.device):
            terms = model.loss_terms(data.observations, data.actions, data.next_observations)
        model.optimizer.zero_grad()
        terms.objective.mean().backward()
        model.optimizer.step()
        model.n_updates += 1
        return DASPLossTerms(*(term.detach() for term in terms))

    @th.no_grad()
    def _set_dasp_tau(self) -> None:
        """Set tau: the given number, or the median density loss of the model on dataset transitions."""
        model = self.policy.dasp_model
        if self.dasp_tau != "auto":
            model.set_tau(float(self.dasp_tau))
            return
        assert self.replay_buffer is not None
        n = min(TAU_SAMPLE_SIZE, self.replay_buffer.size())
        data = self.replay_buffer.sample(n)
        chunks = zip(data.observations.split(4096), data.actions.split(4096), strict=True)
        losses = th.cat([model.density_loss(obs, actions) for obs, actions in chunks])
        model.set_tau(losses.median().item())
        self.logger.record("dasp/tau", model.tau.item())

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """Gradient steps of Algorithm 1: critics, then actor with the DASP term, then targets.

        :param gradient_steps: number of gradient steps
        :param batch_size: minibatch size
        """
        assert self.replay_buffer is not None
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)
        dasp_model = self.policy.dasp_model

        for _ in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            obs, n = data.observations, batch_size
            noisy_obs = obs + self.state_noise * th.randn_like(obs)
            # each phase runs its forward pass in its own autocast region and its update outside it
            with autocast(self._precision, self.device):
                # one actor pass for the dataset states, the next states of the TD target and, with DASP, the
                # perturbed states s_hat (all with the actor of this step, before its update)
                states = [obs, data.next_observations] + ([noisy_obs] if self.dasp_alpha > 0 else [])
                actions_all, log_prob_all = self.actor.action_log_prob(th.cat(states))
            actions_pi, log_prob = actions_all[:n], log_prob_all[:n]
            next_actions, next_log_prob = actions_all[n : 2 * n].detach(), log_prob_all[n : 2 * n].detach()
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()
                self._train_stats["ent_coef_loss"] = ent_coef_loss.detach()
            else:
                ent_coef = self.ent_coef_tensor

            # critics: every member toward the pessimistic (min over members) soft target
            with autocast(self._precision, self.device):
                target_q = self._target_q(data, next_actions, next_log_prob, ent_coef)
                current_q = self.critic(obs, data.actions)
                critic_loss = 0.5 * ((current_q - target_q) ** 2).mean(dim=1).sum()
                if self.dasp_critic_lambda > 0:  # the authors' variant: Q(s_hat, a) toward Q(s, a) - lambda R
                    with th.no_grad():
                        penalty = self.dasp_critic_lambda * dasp_model.score(noisy_obs, data.actions)
                    noisy_q = self.critic(noisy_obs, data.actions)
                    critic_loss = critic_loss + 0.5 * ((noisy_q - (current_q.detach() - penalty)) ** 2).mean(1).sum()
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            # actor: min over critics, entropy, and the DASP score of the actions taken at s_hat
            with autocast(self._precision, self.device):
                with frozen(self.critic):
                    q_pi = self.critic(obs, actions_pi).min(dim=0).values
                actor_loss = (ent_coef * log_prob - q_pi).mean()
                if self.dasp_alpha > 0:
                    with frozen(dasp_model):
                        score = dasp_model.score(noisy_obs, actions_all[2 * n :])
                    actor_loss = actor_loss - self.dasp_alpha * score.mean()
            if self.dasp_alpha > 0:
                score = score.detach()
                self._train_stats.update(
                    dasp_score=score.mean(),
                    safety_score=th.exp(score).mean(),
                    clipped_fraction=(score >= -dasp_model.tau).float().mean(),
                )
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            self._n_updates += 1
            if self._n_updates % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            if self.dasp_finetune and self.uses_dasp:
                self._train_stats["dasp_loss"] = self._dasp_update().total.mean()

            self._train_stats.update(
                actor_loss=actor_loss.detach(),
                critic_loss=critic_loss.detach(),
                ent_coef=th.as_tensor(ent_coef).detach().reshape(()),
                q_mean=current_q.detach().mean(),
            )

    @th.no_grad()
    def _target_q(
        self, data: ReplayBufferSamples, next_actions: th.Tensor, next_log_prob: th.Tensor, ent_coef: th.Tensor
    ) -> th.Tensor:
        """Soft TD target ``r + gamma (1 - done) (min_i Q'_i(s', a') - ent_coef log pi(a'|s'))``.

        :param data: a batch of transitions (``done`` is set by terminations only)
        :param next_actions: actions a' ~ pi(s') at the batch's next states
        :param next_log_prob: their log-probability
        :param ent_coef: the entropy coefficient
        :return: the target of every critic, shape (batch,)
        """
        next_q = self.critic_target(data.next_observations, next_actions).min(dim=0).values
        return data.rewards.squeeze(-1) + (1 - data.dones.squeeze(-1)) * self.gamma * (
            next_q - ent_coef * next_log_prob
        )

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
                "DASP needs an env for its callbacks and spaces: pass env=... or a dataset with an env spec"
            )
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
