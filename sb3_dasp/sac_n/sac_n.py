"""SAC-N: offline SAC with N critics and the min over members (An et al., 2021), the base of EDAC, RORL and DASP."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch as th
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.utils import polyak_update

from sb3_dasp.common.offline_sac import OfflineSAC
from sb3_dasp.common.policies import ActorSample
from sb3_dasp.common.precision import autocast
from sb3_dasp.common.torch_utils import frozen


class LossTerms(dict[str, th.Tensor]):
    """The named scalar terms of one loss; the optimiser steps on their sum. Each is logged as ``train/<name>_loss``."""

    @property
    def total(self) -> th.Tensor:
        """The sum of the terms."""
        return th.stack(list(self.values())).sum()


@dataclass
class TrainBatch:
    """One gradient step's data and the actor's samples on it, drawn before any network is updated.

    :param data: the dataset transitions
    :param pi: reparametrised actions at the dataset states, with their graph to the actor
    :param next_actions: actions a' ~ pi(.|s') at the next states (detached)
    :param next_log_prob: their log-probability (detached)
    :param ent_coef: the entropy coefficient of this step's losses (its value before this step's update)
    :param cache: tensors that several terms share (a perturbed actor pass, the critics' Q of the data)
    """

    data: ReplayBufferSamples
    pi: ActorSample
    next_actions: th.Tensor
    next_log_prob: th.Tensor
    ent_coef: th.Tensor
    cache: dict[str, Any] = field(default_factory=dict)


class SACN(OfflineSAC):
    """
    SAC-N (An et al., "Uncertainty-Based Offline Reinforcement Learning with Diversified Q-Ensemble", 2021):
    offline SAC whose N critics are each regressed to the min over the N target critics. Pessimism comes from the
    ensemble size alone.

    Each gradient step, in the order of the RORL and DASP code: one actor pass at the dataset and next states,
    the entropy coefficient's update, then the actor's and the critics' losses, both computed with the networks
    (and the entropy coefficient) as they were at the start of the step, then the actor's and the critics'
    updates and the Polyak targets.
    The losses are sums of named terms, from :meth:`compute_actor_loss` and :meth:`compute_critic_loss`, which
    subclasses extend; each term is logged under ``train/``.

    The parameters are those of :class:`~sb3_dasp.common.offline_sac.OfflineSAC`.
    """

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """Gradient steps: entropy coefficient, then actor and critics, then targets.

        :param gradient_steps: number of gradient steps
        :param batch_size: minibatch size
        """
        assert self.replay_buffer is not None
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)

        for _ in range(gradient_steps):
            self._train_stats.clear()  # this step's statistics only: a term not computed now is not logged
            batch = self._sample_batch(batch_size)
            actor_terms, critic_terms = self._step_losses(batch)
            actor_loss, critic_loss = actor_terms.total, critic_terms.total
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()
            self._after_update(batch)

            self._n_updates += 1
            if self._n_updates % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)

            for name, value in (*actor_terms.items(), *critic_terms.items()):
                self._train_stats[f"{name}_loss"] = value.detach()
            self._train_stats.update(
                actor_loss=actor_loss.detach(),
                critic_loss=critic_loss.detach(),
                ent_coef=batch.ent_coef.detach().reshape(()),
                q_mean=batch.cache["q_data"].detach().mean(),
            )

    def _step_losses(self, batch: TrainBatch) -> tuple[LossTerms, LossTerms]:
        """The step's actor and critic loss terms on its batch, in that order, each loss's forward passes in an
        autocast region of its own (its update runs outside it).

        :param batch: the step's batch
        :return: the actor's terms and the critics' terms
        """
        with autocast(self._precision, self.device):
            actor_terms = self.compute_actor_loss(batch)
        with autocast(self._precision, self.device):
            critic_terms = self.compute_critic_loss(batch)
        return actor_terms, critic_terms

    def _sample_batch(self, batch_size: int, update_ent_coef: bool = True) -> TrainBatch:
        """Sample the step's transitions, run the actor at their states and next states, update the entropy
        coefficient.

        :param batch_size: number of transitions
        :param update_ent_coef: take the entropy coefficient's step (False: leave it, and every parameter, as it is,
            for measuring a step's losses and gradients without taking it)
        :return: the batch, with the entropy coefficient as it was before its step, which the losses use
        """
        assert self.replay_buffer is not None
        data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
        with autocast(self._precision, self.device):
            sample = self.actor.sample(th.cat([data.observations, data.next_observations]))
        pi = ActorSample(*(tensor[:batch_size] for tensor in sample))
        next_actions = sample.actions[batch_size:].detach()
        next_log_prob = sample.log_prob[batch_size:].detach()
        ent_coef = self.current_ent_coef()
        if update_ent_coef:
            self._update_ent_coef(pi.log_prob)
        return TrainBatch(data, pi, next_actions, next_log_prob, ent_coef)

    def _update_ent_coef(self, log_prob: th.Tensor) -> None:
        """One step of the learned entropy coefficient toward the target entropy (SAC's). The step's losses use the
        coefficient from before it, as the RORL and DASP code does (it takes ``alpha = log_alpha.exp()`` before
        its alpha optimiser steps), so the step may come first.

        :param log_prob: log-probability of the actor's actions at the dataset states
        """
        if self.ent_coef_optimizer is None or self.log_ent_coef is None:
            return
        ent_coef_loss = -(self.log_ent_coef * (log_prob.detach() + self.target_entropy)).mean()
        self.ent_coef_optimizer.zero_grad()
        ent_coef_loss.backward()
        self.ent_coef_optimizer.step()
        self._train_stats["ent_coef_loss"] = ent_coef_loss.detach()

    def current_ent_coef(self) -> th.Tensor:
        """The entropy coefficient as it is now: the fixed one, or exp of the learned log (detached).

        :return: a scalar tensor
        """
        if self.log_ent_coef is None:
            return self.ent_coef_tensor
        return th.exp(self.log_ent_coef.detach())

    def compute_actor_loss(self, batch: TrainBatch) -> LossTerms:
        """The actor's loss terms: SAC's ``policy`` term ``ent_coef log pi(a|s) - min_i Q_i(s, a)``, a ~ pi(.|s).

        :param batch: the step's batch
        :return: the named terms
        """
        with frozen(self.critic):
            q_pi = self.critic(batch.data.observations, batch.pi.actions).min(dim=0).values
        return LossTerms(policy=(batch.ent_coef * batch.pi.log_prob - q_pi).mean())

    def compute_critic_loss(self, batch: TrainBatch) -> LossTerms:
        """The critics' loss terms: ``td``, every member regressed to the pessimistic soft target (squared error,
        mean over the batch, sum over members). Caches the members' Q of the data as ``batch.cache["q_data"]``.

        :param batch: the step's batch
        :return: the named terms
        """
        target_q = self._target_q(batch)
        q_data = self.critic(batch.data.observations, batch.data.actions)
        batch.cache["q_data"] = q_data
        return LossTerms(td=((q_data - target_q) ** 2).mean(dim=1).sum())

    @th.no_grad()
    def _target_q(self, batch: TrainBatch) -> th.Tensor:
        """Soft TD target ``r + gamma (1 - done) (min_i Q'_i(s', a') - ent_coef log pi(a'|s'))``.

        :param batch: the step's batch (``done`` is set by terminations only)
        :return: the target of every critic, shape (batch,)
        """
        data = batch.data
        next_q = self.critic_target(data.next_observations, batch.next_actions).min(dim=0).values
        return data.rewards.squeeze(-1) + (1 - data.dones.squeeze(-1)) * self.gamma * (
            next_q - batch.ent_coef * batch.next_log_prob
        )

    def _after_update(self, batch: TrainBatch) -> None:
        """Updates of other networks after the actor's and critics' (none here).

        :param batch: the step's batch
        """
