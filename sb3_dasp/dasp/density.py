"""The paper's DASP model, a variational dynamics-and-density model (section 4.2 and Theorem 1), :class:`DASPModel`,
and what every DASP model offers the algorithm, :class:`BaseDASPModel` (the authors' code's model is in
:mod:`sb3_dasp.dasp.authors_model`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar, NamedTuple

import torch as th
from torch import nn

from sb3_dasp.common.torch_utils import HALF_LOG_2PI, fp32_output, kl_diag_normal
from sb3_dasp.common.validation import check_choice, check_number

if TYPE_CHECKING:
    from sb3_dasp.dasp.authors_model import AuthorsLossTerms

#: The range of the DASP model's Gaussians' log std (the same numbers as the actor's bounds, set on their own).
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
#: The forward models of :class:`DASPModel`.
FORWARD_MODELS = ("latent", "residual")
#: The paper's model's forward model by default: the residual one, the variant whose score passes the validity
#: study (the latent one rates the consequences of random actions nearly as dense as those of the data's).
DEFAULT_FORWARD_MODEL = "residual"
#: The DASP models a :class:`~sb3_dasp.dasp.policies.DASPPolicy` can hold: the paper's (:class:`DASPModel`) and the
#: authors' code's (:class:`~sb3_dasp.dasp.authors_model.AuthorsDASPModel`).
DASP_MODELS = ("paper", "authors")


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


def mlp(in_dim: int, hidden_dim: int, out_dim: int) -> tuple[nn.Sequential, nn.Linear]:
    """Two hidden ReLU layers (the paper's appendix table) and a separate output layer.

    :param in_dim: input width
    :param hidden_dim: width of both hidden layers
    :param out_dim: output width
    :return: the hidden layers and the output layer
    """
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
        self.hidden, self.out = mlp(in_dim, hidden_dim, 2 * out_dim)
        self.log_std_bounds = log_std_bounds

    def forward(self, x: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """:param x: inputs, (batch, in_dim)
        :return: mean and clamped log std, each (batch, out_dim)"""
        mean, log_std = fp32_output(self.out, self.hidden(x)).chunk(2, dim=-1)
        return mean, log_std.clamp(*self.log_std_bounds)


def kl_standard_normal(mean: th.Tensor, log_std: th.Tensor) -> th.Tensor:
    """Closed-form ``KL(N(mean, std^2) || N(0, I))`` of a diagonal Gaussian, summed over dimensions.

    :param mean: the Gaussian's mean, (..., dim)
    :param log_std: its log standard deviation, (..., dim)
    :return: the KL, (...)
    """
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
        """Refuse sizes that are not integers of at least one."""
        sizes = dict(obs_dim=self.obs_dim, action_dim=self.action_dim, hidden_dim=self.hidden_dim, z_dim=self.z_dim)
        for name, value in sizes.items():
            check_number(name, value, 1, integer=True)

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
        """The safety measure of the paper's validity study (Table 3): mean of ``exp(R(s, a)) = exp(-penalty)``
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

    The forward model that predicts the scored s' is a residual one by default (:data:`DEFAULT_FORWARD_MODEL`):
    s' = s + g(s, a) with a separate MLP g, trained alongside on the squared error, and scored with the same L_dasp.
    The paper's latent one (``forward_model="latent"``) decodes its predictions from a code, so they lie on the
    data manifold even for actions far from the data, and the density of their consequences is overrated
    (``benchmarks/validity.py``).

    :param obs_dim: state size
    :param action_dim: action size
    :param hidden_dim: width of the two hidden layers of each network (the appendix's h_dim)
    :param z_dim: size of the latent code; None picks ``2 * action_dim``, as in the authors' code
    :param forward_model: ``"residual"`` (s' = s + g(s, a)) or ``"latent"`` (the paper: s' = mean of
        P_phi(s'|z), z ~ q_theta(z|s,a))
    """

    clipped: ClassVar[bool] = True
    #: Width of the hidden layers when none is given (the appendix's h_dim)
    DEFAULT_HIDDEN_DIM: ClassVar[int] = 256

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = DEFAULT_HIDDEN_DIM,
        z_dim: int | None = None,
        forward_model: str = DEFAULT_FORWARD_MODEL,
    ):
        super().__init__()
        self.obs_dim, self.action_dim, self.hidden_dim = obs_dim, action_dim, hidden_dim
        self.z_dim = 2 * action_dim if z_dim is None else z_dim
        self._check_sizes()
        check_choice("forward_model", forward_model, FORWARD_MODELS)
        self.forward_model = forward_model
        self.q_psi = GaussianHead(obs_dim, hidden_dim, self.z_dim)
        self.q_theta = GaussianHead(obs_dim + action_dim, hidden_dim, self.z_dim)
        self.decoder_hidden, self.decoder_out = mlp(self.z_dim, hidden_dim, obs_dim)
        self.decoder_log_std = nn.Parameter(th.zeros(obs_dim))
        if forward_model == "residual":
            self.dynamics_hidden, self.dynamics_out = mlp(obs_dim + action_dim, hidden_dim, obs_dim)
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
        kl_prior = kl_standard_normal(mean_theta, log_std_theta)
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
        check_number("tau", tau)  # NaN would leave the model looking untrained
        self.tau.fill_(float(tau))
