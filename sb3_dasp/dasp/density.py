"""The DASP models: the paper's variational dynamics-and-density model (section 4.2 and Theorem 1),
:class:`DASPModel`, and the model of the authors' code, :class:`AuthorsDASPModel`."""

from __future__ import annotations

import math
from typing import ClassVar, NamedTuple

import torch as th
from torch import nn

from sb3_dasp.common.torch_utils import HALF_LOG_2PI, fp32_output, kl_diag_normal

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
#: The forward models of :class:`DASPModel`.
FORWARD_MODELS = ("latent", "residual")
#: The DASP models a :class:`~sb3_dasp.dasp.policies.DASPPolicy` can hold: the paper's (:class:`DASPModel`) and the
#: authors' code's (:class:`AuthorsDASPModel`).
DASP_MODELS = ("paper", "authors")
#: The clamp of q_psi's log std in the authors' code.
AUTHORS_LOG_STD_MIN, AUTHORS_LOG_STD_MAX = -4.0, 15.0
#: The KL weight beta of the authors' model. Their code builds its VAE as ``VAE(obs_dim, action_dim, 2 * action_dim,
#: max_action, device)``, whose fourth parameter is beta: beta is the action bound, 1 on the MuJoCo tasks.
AUTHORS_BETA = 1.0


class DASPLossTerms(NamedTuple):
    """Per-sample terms of the DASP loss, the negative of the ``eq:obj_para`` bound (nats, states normalised).

    :param reconstruction: ``-E_{z~q_psi(z|s')} log P_phi(s'|z)``: the ELBO's reconstruction of s' from its own code
    :param forward: ``-E_{z~q_theta(z|s,a)} log P_phi(s'|z)``: the reconstruction through q_theta that
        ``eq:loss_dasp`` uses; this path is the forward model
    :param kl_prior: ``KL(q_theta(z|s,a) || N(0, I))``
    :param kl_match: ``KL(q_psi(z|s') || q_theta(z|s,a))``: pulls the (s, a) code onto the code of its consequence
    :param dynamics: ``0.5 ||s' - s - g(s, a)||^2``, the loss of the residual forward model
        (``forward_model="residual"``; zero for the paper's latent forward model). Not part of L_dasp.
    """

    reconstruction: th.Tensor
    forward: th.Tensor
    kl_prior: th.Tensor
    kl_match: th.Tensor
    dynamics: th.Tensor

    @property
    def total(self) -> th.Tensor:
        """The per-sample loss L_dasp, the sum of the paper's four terms (what the score clips)."""
        return self.reconstruction + self.forward + self.kl_prior + self.kl_match

    @property
    def objective(self) -> th.Tensor:
        """The per-sample training loss: L_dasp plus the residual forward model's loss."""
        return self.total + self.dynamics


class AuthorsLossTerms(NamedTuple):
    """Per-sample terms of the training loss of the authors' model (:class:`AuthorsDASPModel`), on states in the
    model's units (normalised by default). Their batch means sum to the authors' loss, whose squared errors and KL
    are means over dimensions.

    :param reconstruction: ``mean_j (decode(z) - s')_j^2`` with z ~ q_psi(z|s'): the VAE's reconstruction of s'
    :param kl_prior: ``beta * KL(q_psi(z|s') || N(0, I)) / z_dim``: the KL per latent dimension, weighted by beta
    :param latent: ``mean_k (q_theta(s, a) - z)_k^2``, z the same sample, detached: regresses the code of (s, a)
        onto the code of its consequence
    """

    reconstruction: th.Tensor
    kl_prior: th.Tensor
    latent: th.Tensor

    @property
    def total(self) -> th.Tensor:
        """The per-sample training loss, the sum of the three terms."""
        return self.reconstruction + self.kl_prior + self.latent

    @property
    def objective(self) -> th.Tensor:
        """The per-sample training loss (the same as :attr:`total`: the model has no separate forward model)."""
        return self.total


def _mlp(in_dim: int, hidden_dim: int, out_dim: int) -> tuple[nn.Sequential, nn.Linear]:
    """Two hidden ReLU layers (the paper's appendix table) and a separate output layer."""
    hidden = nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, hidden_dim), nn.ReLU())
    return hidden, nn.Linear(hidden_dim, out_dim)


class GaussianHead(nn.Module):
    """An MLP that outputs a diagonal Gaussian (mean and log standard deviation).

    :param in_dim: input size
    :param hidden_dim: width of the two hidden layers
    :param out_dim: size of the Gaussian variable
    :param log_std_bounds: the interval the log standard deviation is clamped to
    """

    def __init__(
        self,
        in_dim: int,
        hidden_dim: int,
        out_dim: int,
        log_std_bounds: tuple[float, float] = (LOG_STD_MIN, LOG_STD_MAX),
    ):
        super().__init__()
        self.hidden, self.out = _mlp(in_dim, hidden_dim, 2 * out_dim)
        self.log_std_bounds = log_std_bounds

    def forward(self, x: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean, log_std = fp32_output(self.out, self.hidden(x)).chunk(2, dim=-1)
        return mean, log_std.clamp(*self.log_std_bounds)


def _kl_standard_normal(mean: th.Tensor, log_std: th.Tensor) -> th.Tensor:
    """Closed-form ``KL(N(mean, std^2) || N(0, I))`` of a diagonal Gaussian, summed over dimensions."""
    return 0.5 * (th.exp(2 * log_std) + mean**2 - 1.0).sum(-1) - log_std.sum(-1)


class BaseDASPModel(nn.Module):
    """
    What the DASP algorithm uses of a DASP model: a forward model that predicts s' from (s, a), a density loss of
    that prediction, and the per-sample ``penalty`` both DASP terms minimise, lower where the predicted consequence
    is dense in the data. States are normalised with the dataset's mean and std (buffers ``state_mean`` and
    ``state_std``, set by :meth:`set_state_stats`); ``n_updates`` counts the model's gradient steps.

    Subclasses define :meth:`loss_terms`, :meth:`predict_next`, :meth:`density_loss`, :meth:`score_from_loss`,
    :attr:`is_trained`, :attr:`term_names` and :attr:`penalty_floor`; the score, the penalty, the critic's penalty
    and the safety score follow from them.
    """

    #: Whether the score is clipped at a threshold tau that pretraining sets (then ``tau`` is NaN until it is set).
    clipped: ClassVar[bool]
    obs_dim: int
    action_dim: int
    hidden_dim: int
    z_dim: int
    state_mean: th.Tensor
    state_std: th.Tensor
    tau: th.Tensor
    n_updates: th.Tensor
    #: the model's own optimizer, set by the policy that holds it
    optimizer: th.optim.Optimizer

    def _check_sizes(self) -> None:
        """Refuse sizes below one."""
        if min(self.obs_dim, self.action_dim, self.hidden_dim, self.z_dim) < 1:
            raise ValueError(
                f"{type(self).__name__} sizes must be positive: obs_dim={self.obs_dim}, action_dim={self.action_dim}, "
                f"hidden_dim={self.hidden_dim}, z_dim={self.z_dim}"
            )

    @property
    def is_trained(self) -> bool:
        """Whether the model's pretraining is done, so that ``learn()`` does not pretrain it again."""
        raise NotImplementedError

    @property
    def term_names(self) -> tuple[str, ...]:
        """The names of the loss terms this model computes (logged as ``dasp/<name>``)."""
        raise NotImplementedError

    @property
    def penalty_floor(self) -> th.Tensor | float:
        """The lowest value the penalty takes, subtracted from it in the critic's penalty (tau, or 0 unclipped)."""
        raise NotImplementedError

    def finish_pretraining(self) -> None:
        """Record that pretraining is done (nothing to record by default: the paper's model is trained once its
        threshold tau is set)."""

    def set_state_stats(self, mean: th.Tensor, std: th.Tensor) -> None:
        """Set the state normalisation (dataset mean and std).

        :param mean: per-dimension mean
        :param std: per-dimension standard deviation, positive
        """
        self.state_mean.copy_(th.as_tensor(mean, dtype=th.float32))
        self.state_std.copy_(th.as_tensor(std, dtype=th.float32))

    def _normalize(self, obs: th.Tensor) -> th.Tensor:
        return (obs - self.state_mean) / self.state_std

    def _denormalize(self, obs_n: th.Tensor) -> th.Tensor:
        return obs_n * self.state_std + self.state_mean

    @staticmethod
    def _sample(mean: th.Tensor, log_std: th.Tensor) -> th.Tensor:
        """A reparametrised sample of the diagonal Gaussian N(mean, exp(log_std)^2)."""
        return mean + th.exp(log_std) * th.randn_like(mean)

    def loss_terms(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> DASPLossTerms | AuthorsLossTerms:
        """Per-sample terms of the training loss on transitions (s, a, s').

        :param obs: states s, raw units, shape (batch, obs_dim)
        :param actions: actions a, shape (batch, action_dim)
        :param next_obs: next states s', raw units
        :return: the per-sample terms (``objective`` is the training loss)
        """
        raise NotImplementedError

    def loss(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """The training loss: the batch mean of the per-sample objective of :meth:`loss_terms`.

        :param obs: states s, raw units
        :param actions: actions a
        :param next_obs: next states s', raw units
        :return: scalar loss
        """
        return self.loss_terms(obs, actions, next_obs).objective.mean()

    def predict_next(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The forward model: predicted next states, differentiable in the actions.

        :param obs: states, raw units
        :param actions: actions
        :return: predicted next states, raw units
        """
        raise NotImplementedError

    def density_loss(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor | None = None) -> th.Tensor:
        """Per-sample density loss of the consequence of (s, a), low where it is dense in the data.

        :param obs: states, raw units
        :param actions: actions
        :param next_obs: next states (raw units) to score; None scores the model's own prediction
        :return: per-sample loss, shape (batch,)
        """
        raise NotImplementedError

    def score_from_loss(self, loss: th.Tensor) -> th.Tensor:
        """The score R of per-sample losses from :meth:`density_loss` (higher is safer).

        :param loss: per-sample density losses
        :return: per-sample score
        """
        raise NotImplementedError

    def score(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor | None = None) -> th.Tensor:
        """The DASP score R(s, a) of the predicted consequence (or of ``next_obs``): higher means denser (safer).
        The gradient flows to ``actions`` (and to ``obs``).

        :param obs: states, raw units
        :param actions: actions
        :param next_obs: next states to score instead of the model's prediction (the true simulator's, say)
        :return: per-sample score, shape (batch,)
        """
        return self.score_from_loss(self.density_loss(obs, actions, next_obs))

    def penalty(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor | None = None) -> th.Tensor:
        """The per-sample quantity the DASP actor term minimises, the negative score: ``max(L, tau)`` for the
        paper's model, the authors' loss R for theirs. Lower is safer.

        :param obs: states, raw units
        :param actions: actions
        :param next_obs: next states to score instead of the model's prediction
        :return: per-sample penalty, shape (batch,)
        """
        return -self.score(obs, actions, next_obs)

    def critic_penalty(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The per-sample penalty the DASP critic term subtracts from the Q-smoothing reference: the penalty above
        its floor, ``max(L - tau, 0)`` for the paper's model, R for the authors'.

        :param obs: states, raw units
        :param actions: actions
        :return: per-sample penalty, non-negative, shape (batch,)
        """
        return self.penalty(obs, actions) - self.penalty_floor

    def safety_score(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor | None = None) -> th.Tensor:
        """The safety measure of the paper's validity study (Table 4): mean of ``exp(R(s, a)) = exp(-penalty)``
        over the batch, in (0, exp(-tau)] for the paper's model.

        :param obs: states, raw units
        :param actions: actions
        :param next_obs: next states to score instead of the model's prediction
        :return: scalar
        """
        return th.exp(self.score(obs, actions, next_obs)).mean()


class DASPModel(BaseDASPModel):
    """
    The DASP module (paper, section 4.2): encoders q_psi(z|s') and q_theta(z|s,a), decoder P_phi(s'|z), prior
    N(0, I). One model is both a forward dynamics model, P_hat(s'|s,a) = P_phi(s'|z) with z ~ q_theta(z|s,a),
    and a density model: the bound of ``eq:obj_para`` evaluated at a predicted s' scores its data density.

    States are normalised with the dataset's mean and std (buffers, set by :meth:`set_state_stats`), so that no
    state dimension dominates the loss. The decoder is the Gaussian N(mu_phi(z), sigma_phi^2) of the paper's
    parametrisation, with a learned per-dimension sigma_phi: with a fixed unit variance (the squared error of
    ``eq:loss_dasp``) the code is not worth its KL cost on normalised states and the posterior collapses onto the
    prior, which leaves the score blind to actions.

    The forward model that predicts the scored s' is the paper's latent one by default. Its predictions are
    decoded from a code, so they lie on the data manifold even for actions far from the data, and the density of
    their consequences is overrated (``benchmarks/validity.py``). ``forward_model="residual"`` predicts
    s' = s + g(s, a) with a separate MLP g, trained alongside on the squared error, and scores that prediction
    with the same L_dasp.

    :param obs_dim: state size
    :param action_dim: action size
    :param hidden_dim: width of the two hidden layers of each network (the appendix's h_dim)
    :param z_dim: size of the latent code; None picks ``2 * action_dim``, as in the authors' code
    :param forward_model: ``"latent"`` (the paper: s' = mean of P_phi(s'|z), z ~ q_theta(z|s,a)) or
        ``"residual"`` (s' = s + g(s, a))
    """

    clipped: ClassVar[bool] = True

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = 256,
        z_dim: int | None = None,
        forward_model: str = "latent",
    ):
        super().__init__()
        self.obs_dim, self.action_dim, self.hidden_dim = obs_dim, action_dim, hidden_dim
        self.z_dim = 2 * action_dim if z_dim is None else z_dim
        self._check_sizes()
        if forward_model not in FORWARD_MODELS:
            raise ValueError(f"forward_model={forward_model!r} is not one of {FORWARD_MODELS}")
        self.forward_model = forward_model
        self.q_psi = GaussianHead(obs_dim, hidden_dim, self.z_dim)
        self.q_theta = GaussianHead(obs_dim + action_dim, hidden_dim, self.z_dim)
        self.decoder_hidden, self.decoder_out = _mlp(self.z_dim, hidden_dim, obs_dim)
        self.decoder_log_std = nn.Parameter(th.zeros(obs_dim))
        if forward_model == "residual":
            self.dynamics_hidden, self.dynamics_out = _mlp(obs_dim + action_dim, hidden_dim, obs_dim)
        self.register_buffer("state_mean", th.zeros(obs_dim))
        self.register_buffer("state_std", th.ones(obs_dim))
        # the score threshold tau (NaN until set) and the number of gradient steps the model has been trained for
        self.register_buffer("tau", th.tensor(float("nan")))
        self.register_buffer("n_updates", th.tensor(0, dtype=th.int64))

    @property
    def is_trained(self) -> bool:
        """Whether the model has been (pre)trained and its threshold tau set."""
        return bool(self.n_updates.item() > 0 and not th.isnan(self.tau).item())

    @property
    def term_names(self) -> tuple[str, ...]:
        """The four terms of L_dasp, and the residual forward model's loss when there is one."""
        names = ("reconstruction", "forward", "kl_prior", "kl_match")
        return (*names, "dynamics") if self.forward_model == "residual" else names

    @property
    def penalty_floor(self) -> th.Tensor:
        """The threshold tau: the penalty ``max(L, tau)`` never falls below it."""
        return self.tau

    def _decode(self, z: th.Tensor) -> th.Tensor:
        """Mean of P_phi(s'|z), in normalised units."""
        return fp32_output(self.decoder_out, self.decoder_hidden(z))

    def _nll(self, mean: th.Tensor, target: th.Tensor) -> th.Tensor:
        """``-log P_phi(target | z)`` of the Gaussian decoder (mean from z, learned per-dimension std), summed."""
        log_std = self.decoder_log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        return (0.5 * ((mean - target) * th.exp(-log_std)) ** 2 + log_std + HALF_LOG_2PI).sum(-1)

    def _residual_next(self, obs_n: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The residual forward model's prediction s + g(s, a), in normalised units."""
        return obs_n + fp32_output(self.dynamics_out, self.dynamics_hidden(th.cat([obs_n, actions], dim=-1)))

    def _terms(self, obs_n: th.Tensor, actions: th.Tensor, next_obs_n: th.Tensor | None = None) -> DASPLossTerms:
        """The terms of L_dasp on normalised states (reparametrised single-sample estimates of the expectations).

        With ``next_obs_n=None`` the next state is the model's own prediction (the score's L_dasp(s, a, s'_hat)).
        Decoder passes that do not depend on each other share one batched call. ``dynamics`` is left at zero.
        """
        if next_obs_n is None and self.forward_model == "residual":
            next_obs_n = self._residual_next(obs_n, actions)
        mean_theta, log_std_theta = self.q_theta(th.cat([obs_n, actions], dim=-1))
        z_theta = self._sample(mean_theta, log_std_theta)
        if next_obs_n is None:  # latent forward model: predict s'_hat and reconstruct it in one decoder pass
            next_obs_n, forward_pred = self._decode(th.cat([self._sample(mean_theta, log_std_theta), z_theta])).chunk(2)
            mean_psi, log_std_psi = self.q_psi(next_obs_n)
            reconstruction = self._decode(self._sample(mean_psi, log_std_psi))
        else:
            mean_psi, log_std_psi = self.q_psi(next_obs_n)
            reconstruction, forward_pred = self._decode(th.cat([self._sample(mean_psi, log_std_psi), z_theta])).chunk(2)
        kl_prior = _kl_standard_normal(mean_theta, log_std_theta)
        return DASPLossTerms(
            reconstruction=self._nll(reconstruction, next_obs_n),
            forward=self._nll(forward_pred, next_obs_n),
            kl_prior=kl_prior,
            kl_match=kl_diag_normal(mean_psi, log_std_psi, mean_theta, log_std_theta),
            dynamics=th.zeros_like(kl_prior),
        )

    def loss_terms(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> DASPLossTerms:
        """Per-sample terms of L_dasp(s, a, s') (``eq:obj_para`` with analytic KLs, ``eq:loss_dasp``), and the loss
        of the residual forward model when there is one.

        :param obs: states s, raw units, shape (batch, obs_dim)
        :param actions: actions a, shape (batch, action_dim)
        :param next_obs: next states s', raw units
        :return: the per-sample terms
        """
        obs_n, next_obs_n = self._normalize(obs), self._normalize(next_obs)
        terms = self._terms(obs_n, actions, next_obs_n)
        if self.forward_model == "residual":
            error = self._residual_next(obs_n, actions) - next_obs_n
            terms = terms._replace(dynamics=0.5 * (error**2).sum(-1))
        return terms

    def predict_next(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The forward model P_hat(s'|s,a), differentiable in a: a sample z ~ q_theta(z|s,a) decoded to the mean of
        P_phi(s'|z) (``forward_model="latent"``), or s + g(s, a) (``"residual"``).

        :param obs: states, raw units
        :param actions: actions
        :return: predicted next states, raw units
        """
        obs_n = self._normalize(obs)
        if self.forward_model == "residual":
            next_obs_n = self._residual_next(obs_n, actions)
        else:
            mean_theta, log_std_theta = self.q_theta(th.cat([obs_n, actions], dim=-1))
            next_obs_n = self._decode(self._sample(mean_theta, log_std_theta))
        return self._denormalize(next_obs_n)

    def density_loss(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor | None = None) -> th.Tensor:
        """Per-sample L_dasp(s, a, s') in nats per state dimension, with s' predicted by the model when not given.

        This is the quantity the score clips: low means the consequence of (s, a) is dense in the data.

        :param obs: states, raw units
        :param actions: actions
        :param next_obs: next states (raw units); None uses ``predict_next(obs, actions)``
        :return: per-sample loss, shape (batch,)
        """
        next_obs_n = None if next_obs is None else self._normalize(next_obs)
        return self._terms(self._normalize(obs), actions, next_obs_n).total / self.obs_dim

    def score_from_loss(self, loss: th.Tensor) -> th.Tensor:
        """The score R of ``eq:calculationofscore``, ``-max(L, tau)``, of per-sample losses L from
        :meth:`density_loss`.

        Higher means the consequence has higher data density (safer). Once the loss is below tau the consequence
        is dense enough and the score is clipped (no gradient): the aim is density above a threshold, not maximal
        likelihood.

        :param loss: per-sample L_dasp in nats per state dimension
        :return: per-sample score
        """
        if th.isnan(self.tau):
            raise RuntimeError("DASPModel.tau is not set: pretrain the model (DASP.pretrain_dasp) or set_tau() first")
        return -th.clamp(loss, min=self.tau)

    def set_tau(self, tau: float) -> None:
        """Set the score threshold tau (nats per state dimension).

        :param tau: the threshold
        """
        self.tau.fill_(float(tau))


class AuthorsDASPModel(BaseDASPModel):
    """
    The DASP model of the authors' code (``dasp_model/vae.py``): a VAE of next states whose code is also predicted
    from (s, a). q_psi(z|s') is a diagonal Gaussian (log std clamped to [-4, 15], as there), q_theta(s, a) outputs
    a code z directly and the decoder outputs s' directly; each network has two hidden ReLU layers.

    - Training loss: ``MSE(decode(z), s') + beta * KL(q_psi(z|s') || N(0, I)) + MSE(q_theta(s, a), z)``,
      z ~ q_psi(z|s') detached in the last term (:class:`AuthorsLossTerms`; squared errors and KL averaged over
      dimensions, as the authors' code does).
    - Forward model: s'_hat = decode(q_theta(s, a)), deterministic.
    - Density loss R(s, a) (the authors' ``R_loss``): ``mean_j (decode(z) - s'_hat)_j^2 + beta * KL(q_psi(z|s'_hat)
      || N(0, I)) / z_dim`` with z ~ q_psi(z|s'_hat) and the squared error taken against the detached s'_hat, so
      that the gradient to the action runs through the encoder q_psi. Lower is denser (safer); not clipped, no
      threshold tau (the ``tau`` buffer is NaN and is not saved). The score is -R, the safety score mean exp(-R).

    By default, unlike the authors' code, which feeds raw states to its VAE, states are normalised with the
    dataset's mean and std, as in :class:`DASPModel`, so that no state dimension dominates the squared errors; the
    scale of R, and so the weights that multiply it, then differ from theirs by the state scales.
    ``normalize_states=False`` scores raw states, as they do.

    :param obs_dim: state size
    :param action_dim: action size
    :param hidden_dim: width of the two hidden layers of each network (750 in the authors' code)
    :param z_dim: size of the latent code; None picks ``2 * action_dim``, as in the authors' code
    :param beta: weight of the KL term, in training and in R (the authors' code: the action bound, 1)
    :param normalize_states: normalise states with the dataset's mean and std (False: raw states, as the authors)
    """

    clipped: ClassVar[bool] = False
    pretrained: th.Tensor

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = 750,
        z_dim: int | None = None,
        beta: float = AUTHORS_BETA,
        normalize_states: bool = True,
    ):
        super().__init__()
        self.normalize_states = normalize_states
        self.obs_dim, self.action_dim, self.hidden_dim = obs_dim, action_dim, hidden_dim
        self.z_dim = 2 * action_dim if z_dim is None else z_dim
        self._check_sizes()
        if not (math.isfinite(beta) and beta >= 0):
            raise ValueError(f"beta={beta} must be a finite number >= 0")
        self.beta = float(beta)
        self.q_psi = GaussianHead(obs_dim, hidden_dim, self.z_dim, (AUTHORS_LOG_STD_MIN, AUTHORS_LOG_STD_MAX))
        self.q_theta_hidden, self.q_theta_out = _mlp(obs_dim + action_dim, hidden_dim, self.z_dim)
        self.decoder_hidden, self.decoder_out = _mlp(self.z_dim, hidden_dim, obs_dim)
        self.register_buffer("state_mean", th.zeros(obs_dim))
        self.register_buffer("state_std", th.ones(obs_dim))
        # no threshold: NaN, kept out of the state dict
        self.register_buffer("tau", th.tensor(float("nan")), persistent=False)
        # the number of gradient steps the model has been trained for, and whether its pretraining is done (it
        # may have had zero steps: by default the model is trained jointly with the RL from the first step)
        self.register_buffer("n_updates", th.tensor(0, dtype=th.int64))
        self.register_buffer("pretrained", th.tensor(False))

    @property
    def is_trained(self) -> bool:
        """Whether the pretraining that ``learn()`` runs first is done (by default it has zero steps)."""
        return bool(self.pretrained.item())

    @property
    def term_names(self) -> tuple[str, ...]:
        """The three terms of the training loss."""
        return AuthorsLossTerms._fields

    @property
    def penalty_floor(self) -> float:
        """0: R is not clipped, so the critic's penalty is R itself."""
        return 0.0

    def finish_pretraining(self) -> None:
        """Record that pretraining is done, so that a later ``learn()`` does not pretrain again."""
        self.pretrained.fill_(True)

    def _normalize(self, obs: th.Tensor) -> th.Tensor:
        # raw states pass through when not normalising (the statistics are still stored)
        return super()._normalize(obs) if self.normalize_states else obs

    def _denormalize(self, obs_n: th.Tensor) -> th.Tensor:
        return super()._denormalize(obs_n) if self.normalize_states else obs_n

    def _encode(self, obs_n: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The code q_theta(s, a), deterministic, from normalised states."""
        return fp32_output(self.q_theta_out, self.q_theta_hidden(th.cat([obs_n, actions], dim=-1)))

    def _decode(self, z: th.Tensor) -> th.Tensor:
        """The decoder's next state, in normalised units."""
        return fp32_output(self.decoder_out, self.decoder_hidden(z))

    def _vae_terms(self, next_obs_n: th.Tensor, target: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """The VAE's per-sample reconstruction error against ``target`` and beta-weighted KL per latent dimension
        at the normalised next states, and the code sampled from q_psi.

        :param next_obs_n: the normalised next states that q_psi encodes
        :param target: what the decoded sample is compared with (the same states, or them detached)
        :return: reconstruction error, weighted KL, the code z
        """
        mean, log_std = self.q_psi(next_obs_n)
        z = self._sample(mean, log_std)
        reconstruction = ((self._decode(z) - target) ** 2).mean(-1)
        kl = self.beta * _kl_standard_normal(mean, log_std) / self.z_dim
        return reconstruction, kl, z

    def loss_terms(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> AuthorsLossTerms:
        """Per-sample terms of the authors' training loss on (s, a, s').

        :param obs: states s, raw units, shape (batch, obs_dim)
        :param actions: actions a, shape (batch, action_dim)
        :param next_obs: next states s', raw units
        :return: the per-sample terms
        """
        next_obs_n = self._normalize(next_obs)
        reconstruction, kl, z = self._vae_terms(next_obs_n, next_obs_n)
        latent = ((self._encode(self._normalize(obs), actions) - z.detach()) ** 2).mean(-1)
        return AuthorsLossTerms(reconstruction=reconstruction, kl_prior=kl, latent=latent)

    def predict_next(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The forward model s'_hat = decode(q_theta(s, a)), deterministic and differentiable in a.

        :param obs: states, raw units
        :param actions: actions
        :return: predicted next states, raw units
        """
        return self._denormalize(self._decode(self._encode(self._normalize(obs), actions)))

    def density_loss(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor | None = None) -> th.Tensor:
        """The authors' R(s, a) (their ``R_loss``) at the predicted next state, or at ``next_obs`` when given.

        :param obs: states, raw units
        :param actions: actions
        :param next_obs: next states (raw units) to score; None scores ``predict_next(obs, actions)``
        :return: per-sample R, shape (batch,)
        """
        if next_obs is None:
            next_obs_n = self._decode(self._encode(self._normalize(obs), actions))
        else:
            next_obs_n = self._normalize(next_obs)
        reconstruction, kl, _ = self._vae_terms(next_obs_n, next_obs_n.detach())
        return reconstruction + kl

    def score_from_loss(self, loss: th.Tensor) -> th.Tensor:
        """The score -R of per-sample losses R from :meth:`density_loss`: no clip, no threshold.

        :param loss: per-sample R
        :return: per-sample score
        """
        return -loss
