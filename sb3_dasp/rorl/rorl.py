"""RORL: SAC-N with policy smoothing, Q smoothing and an OOD-action uncertainty penalty (Yang et al., 2022)."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from minari import MinariDataset
from stable_baselines3.common.type_aliases import GymEnv

from sb3_dasp.common.ensemble import DEFAULT_N_CRITICS
from sb3_dasp.common.policies import OfflineSACPolicy
from sb3_dasp.common.precision import full_precision
from sb3_dasp.common.torch_utils import kl_diag_normal, perturb
from sb3_dasp.common.validation import check_number
from sb3_dasp.presets import preset
from sb3_dasp.sac_n.sac_n import SACN, LossTerms, TrainBatch

#: The defaults of RORL's terms: the authors' hopper-medium settings (``sb3_dasp.presets``; the preset's
#: ``normalize_observations=True`` is not RORL's default, which stays SB3's raw observations).
DEFAULTS = preset("hopper-medium", "rorl")


def expectile_loss(deviation: th.Tensor, tau: float) -> th.Tensor:
    """RORL's asymmetric squared deviation: ``(1 - tau) * max(d, 0)^2 + tau * min(d, 0)^2``, elementwise.

    :param deviation: the deviations d
    :param tau: the weight of the negative ones (``q_smooth_tau``)
    :return: the loss, shaped as ``deviation``
    """
    return (1 - tau) * deviation.clamp(min=0).square() + tau * deviation.clamp(max=0).square()


class RORL(SACN):
    """
    RORL (Yang et al., "RORL: Robust Offline Reinforcement Learning via Conservative Smoothing", NeurIPS 2022):
    SAC-N with three terms, each at ``num_samples`` (K) perturbations of every dataset state, drawn uniformly in
    an L-infinity ball, the same K offsets for every state of the batch (each term draws its own):

    - ``policy_smooth`` (actor): the symmetric KL between the actor's pre-tanh Gaussians at s and at the perturbed
      state, its max over the K perturbations, averaged over the batch;
    - ``q_smooth`` (critics): each member's ``Q_i(s_hat, a) - Q_i(s, a)`` at the dataset action, in an asymmetric
      squared loss (weight ``1 - q_smooth_tau`` above, ``q_smooth_tau`` below), averaged over members, its max over
      the K perturbations, averaged over the batch;
    - ``ood`` (critics): at perturbed states and actions of the actor there, each member regressed toward its own
      value minus ``beta`` times the members' standard deviation (PBRL's penalty); beta falls linearly from
      ``q_ood_uncertainty_reg`` by ``q_ood_uncertainty_decay`` per gradient step down to
      ``q_ood_uncertainty_reg_min``.

    Parameter names are RORL's, so its per-dataset configurations map one to one (``sb3_dasp.presets``); the
    defaults are the values of its hopper-medium settings, whose radii are in state stds: the authors normalise the
    states, and ``preset("hopper-medium", "rorl")`` does so too (``normalize_observations=True``), while by default
    the radii apply to the raw states. A term whose weight is 0 is not computed: with every weight at 0
    RORL is SAC-N, bit for bit.

    :param policy: the policy model (``"MlpPolicy"``)
    :param env: the environment, for evaluation and spaces; None recovers it from the dataset
    :param dataset: a Minari dataset id, a ``MinariDataset``, or None (when loading)
    :param num_samples: perturbations K per state, for each term
    :param policy_smooth_eps: radius of the policy-smoothing perturbations (raw state units, or state stds with
        ``normalize_observations``)
    :param policy_smooth_reg: weight of the policy-smoothing term
    :param q_smooth_eps: radius of the Q-smoothing perturbations (in the units of ``policy_smooth_eps``)
    :param q_smooth_reg: weight of the Q-smoothing term
    :param q_smooth_tau: expectile of the Q-smoothing loss, in [0, 1] (the weight of a perturbed Q below the clean)
    :param q_ood_eps: radius of the perturbations at which OOD actions are penalised (0: the dataset states; in the
        units of ``policy_smooth_eps``)
    :param q_ood_reg: weight of the OOD-action term (needs ``n_critics >= 2`` when positive)
    :param q_ood_uncertainty_reg: the uncertainty weight beta at the first gradient step
    :param q_ood_uncertainty_reg_min: the value beta decays to, at most ``q_ood_uncertainty_reg``
    :param q_ood_uncertainty_decay: how much beta falls per gradient step
    :param kwargs: the other arguments of :class:`~sb3_dasp.sac_n.SACN` (``n_critics``, ``learning_rate``, ...)
    """

    def __init__(
        self,
        policy: str | type[OfflineSACPolicy] = "MlpPolicy",
        env: GymEnv | str | None = None,
        dataset: str | MinariDataset | None = None,
        *,
        num_samples: int = DEFAULTS["num_samples"],
        policy_smooth_eps: float = DEFAULTS["policy_smooth_eps"],
        policy_smooth_reg: float = DEFAULTS["policy_smooth_reg"],
        q_smooth_eps: float = DEFAULTS["q_smooth_eps"],
        q_smooth_reg: float = DEFAULTS["q_smooth_reg"],
        q_smooth_tau: float = DEFAULTS["q_smooth_tau"],
        q_ood_eps: float = DEFAULTS["q_ood_eps"],
        q_ood_reg: float = DEFAULTS["q_ood_reg"],
        q_ood_uncertainty_reg: float = DEFAULTS["q_ood_uncertainty_reg"],
        q_ood_uncertainty_reg_min: float = DEFAULTS["q_ood_uncertainty_reg_min"],
        q_ood_uncertainty_decay: float = DEFAULTS["q_ood_uncertainty_decay"],
        **kwargs: Any,
    ):
        check_number("num_samples", num_samples, 1, integer=True)
        for name, value in (
            ("policy_smooth_eps", policy_smooth_eps),
            ("policy_smooth_reg", policy_smooth_reg),
            ("q_smooth_eps", q_smooth_eps),
            ("q_smooth_reg", q_smooth_reg),
            ("q_ood_eps", q_ood_eps),
            ("q_ood_reg", q_ood_reg),
            ("q_ood_uncertainty_reg", q_ood_uncertainty_reg),
            ("q_ood_uncertainty_reg_min", q_ood_uncertainty_reg_min),
            ("q_ood_uncertainty_decay", q_ood_uncertainty_decay),
        ):
            check_number(name, value, 0.0)
        check_number("q_smooth_tau", q_smooth_tau, 0.0, 1.0)
        n_critics = kwargs.get("n_critics", DEFAULT_N_CRITICS)
        check_number("n_critics", n_critics, 1, integer=True)
        if q_ood_reg > 0 and n_critics < 2:  # the standard deviation of one member is NaN
            raise ValueError(
                f"q_ood_reg={q_ood_reg} penalises the critics' standard deviation, which needs two members: "
                f"n_critics={n_critics} must be >= 2, or pass q_ood_reg=0"
            )
        if q_ood_uncertainty_reg_min > q_ood_uncertainty_reg:
            raise ValueError(
                f"q_ood_uncertainty_reg_min={q_ood_uncertainty_reg_min} is above the start value "
                f"q_ood_uncertainty_reg={q_ood_uncertainty_reg}: beta only decays, pass a minimum <= the start"
            )
        self.num_samples = num_samples
        self.policy_smooth_eps, self.policy_smooth_reg = policy_smooth_eps, policy_smooth_reg
        self.q_smooth_eps, self.q_smooth_reg, self.q_smooth_tau = q_smooth_eps, q_smooth_reg, q_smooth_tau
        self.q_ood_eps, self.q_ood_reg = q_ood_eps, q_ood_reg
        self.q_ood_uncertainty_reg = q_ood_uncertainty_reg
        self.q_ood_uncertainty_reg_min = q_ood_uncertainty_reg_min
        self.q_ood_uncertainty_decay = q_ood_uncertainty_decay
        super().__init__(policy, env, dataset, **kwargs)

    def _check_observation_space(self, space: spaces.Space) -> None:
        """Refuse observations of more than one dimension when a term perturbs states: its L-infinity ball is over
        a state vector.

        :param space: the model's observation space
        """
        terms = [name for name in ("policy_smooth_reg", "q_smooth_reg", "q_ood_reg") if getattr(self, name) > 0]
        if terms and len(space.shape or ()) != 1:
            raise ValueError(
                f"{type(self).__name__}'s terms {', '.join(terms)} perturb state vectors, and the observations have "
                f"shape {space.shape}: collect the dataset with flat observations (gymnasium's FlattenObservation), "
                "or set those weights to 0 (then the algorithm is SACN)"
            )

    def uncertainty_weight(self) -> float:
        """The OOD term's beta at the current gradient step: linear decay from its start value to its minimum."""
        decayed = self.q_ood_uncertainty_reg - self.q_ood_uncertainty_decay * self._n_updates
        return max(decayed, self.q_ood_uncertainty_reg_min)

    def _perturb(self, obs: th.Tensor, eps: float) -> th.Tensor:
        """K perturbations of every state of ``obs`` within radius ``eps`` (in state stds when normalising).

        :param obs: states, (batch, obs_dim)
        :param eps: radius
        :return: (K * batch, obs_dim), perturbation-major
        """
        scale = self.policy.observation_scale() if self.normalize_observations else 1.0
        return perturb(obs, self.num_samples, eps, scale)

    def compute_actor_loss(self, batch: TrainBatch) -> LossTerms:
        """SAC-N's ``policy`` term and RORL's ``policy_smooth`` term.

        :param batch: the step's batch
        :return: the named terms
        """
        terms = super().compute_actor_loss(batch)
        if self.policy_smooth_reg > 0:
            terms["policy_smooth"] = self.policy_smooth_reg * self._policy_smooth_loss(batch)
        return terms

    def compute_critic_loss(self, batch: TrainBatch) -> LossTerms:
        """SAC-N's ``td`` term and RORL's ``q_smooth`` and ``ood`` terms.

        :param batch: the step's batch
        :return: the named terms
        """
        terms = super().compute_critic_loss(batch)
        if self.q_smooth_reg > 0:
            terms["q_smooth"] = self.q_smooth_reg * self._q_smooth_loss(batch)
        beta = self.uncertainty_weight()
        if self.q_ood_reg > 0 and beta > 0:
            terms["ood"] = self.q_ood_reg * self._ood_loss(batch, beta)
            self._train_stats["ood_beta"] = th.tensor(beta, device=self.device)
        return terms

    def _smoothing_pass(self, batch: TrainBatch) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """The actor at K perturbations of the batch's states, of radius ``policy_smooth_eps``: the perturbed
        states and the pre-tanh Gaussian's mean and log std there. Computed once per step (cached in the batch).

        :param batch: the step's batch
        :return: perturbed states (K * batch, obs_dim), mean and log std (K * batch, action_dim)
        """
        if "smoothing_pass" not in batch.cache:
            perturbed = self._perturb(batch.data.observations, self.policy_smooth_eps)
            with full_precision(self.device):  # in fp32 under bf16 too: the perturbations are below its resolution
                mean, log_std, _ = self.actor.get_action_dist_params(perturbed)
            batch.cache["smoothing_pass"] = perturbed, mean, log_std
        return batch.cache["smoothing_pass"]

    def _policy_smooth_loss(self, batch: TrainBatch) -> th.Tensor:
        """Symmetric KL between pi(.|s) and pi(.|s_hat), pre-tanh; max over the perturbations, batch mean.

        :param batch: the step's batch
        :return: the scalar loss (before its weight)
        """
        _, mean_hat, log_std_hat = self._smoothing_pass(batch)
        mean, log_std = batch.pi.mean, batch.pi.log_std
        if self.resolved_precision != "fp32":  # both sides in fp32 (see _smoothing_pass): the clean one again
            with full_precision(self.device):
                mean, log_std, _ = self.actor.get_action_dist_params(batch.data.observations)
        mean, log_std = mean.repeat(self.num_samples, 1), log_std.repeat(self.num_samples, 1)
        kl = kl_diag_normal(mean, log_std, mean_hat, log_std_hat) + kl_diag_normal(mean_hat, log_std_hat, mean, log_std)
        return kl.view(self.num_samples, -1).max(dim=0).values.mean()

    def _q_smooth_loss(self, batch: TrainBatch) -> th.Tensor:
        """Asymmetric squared deviation of each member's Q at perturbed states from its Q at the dataset state (the
        dataset action at both); mean over members, max over the perturbations, batch mean.

        The max passes the gradient to one perturbation per state, so the critics run on all ``K * batch``
        perturbed states without gradient, to find it, and then with gradient on those ``batch`` states alone: the
        same loss and gradients for about 40% of the term's matmuls at K = 20.

        :param batch: the step's batch
        :return: the scalar loss (before its weight)
        """
        data = batch.data
        k, n = self.num_samples, len(data.observations)
        perturbed = self._perturb(data.observations, self.q_smooth_eps)
        with full_precision(self.device):  # Q at s_hat against Q at s, in fp32 under bf16 too (see _smoothing_pass)
            q_data = batch.cache["q_data"]
            if self.resolved_precision != "fp32":  # the td term's, made in bf16: again in fp32, its gradient kept
                q_data = self.critic(data.observations, data.actions)
            reference = self._q_smooth_reference(batch, perturbed, q_data.unsqueeze(1))
            reference = reference.expand(self.n_critics, k, n)
            with th.no_grad():
                q_perturbed = self.critic(perturbed, data.actions.repeat(k, 1)).view(self.n_critics, k, n)
                worst = expectile_loss(q_perturbed - reference, self.q_smooth_tau).mean(dim=0).argmax(dim=0)
            states = th.arange(n, device=worst.device)
            q_worst = self.critic(perturbed.view(k, n, -1)[worst, states], data.actions)  # (n_critics, batch)
            return expectile_loss(q_worst - reference[:, worst, states], self.q_smooth_tau).mean()

    def _q_smooth_reference(self, batch: TrainBatch, perturbed: th.Tensor, q_data: th.Tensor) -> th.Tensor:
        """The value the Q-smoothing term pulls each member's Q at the perturbed states toward: its Q at the
        dataset state.

        :param batch: the step's batch
        :param perturbed: the perturbed states, (K * batch, obs_dim)
        :param q_data: every member's Q of the data, (n_critics, 1, batch)
        :return: the reference, broadcastable to (n_critics, K, batch)
        """
        return q_data

    def _ood_loss(self, batch: TrainBatch, beta: float) -> th.Tensor:
        """Each member's Q at perturbed states and the actor's actions there, regressed toward itself minus beta
        times the ensemble's standard deviation (detached); mean over samples and members, as RORL's code reduces
        it (the ``td`` term sums over members, so this term weighs 1 / n_critics of what a sum would).

        :param batch: the step's batch
        :param beta: the uncertainty weight of this step
        :return: the scalar loss (before its weight)
        """
        perturbed = self._perturb(batch.data.observations, self.q_ood_eps)
        with th.no_grad():
            ood_actions = self.actor.sample(perturbed).actions
        q_ood = self.critic(perturbed, ood_actions)
        target = (q_ood - beta * q_ood.std(dim=0, keepdim=True)).detach()
        return ((q_ood - target) ** 2).mean()
