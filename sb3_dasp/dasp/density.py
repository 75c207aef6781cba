"""DASPModel: the variational dynamics-and-density model of DASP (paper, section 4.2 and Theorem 1)."""

from __future__ import annotations

from typing import NamedTuple

import torch as th
from torch import nn

from sb3_dasp.common.torch_utils import HALF_LOG_2PI, fp32_output, kl_diag_normal

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
#: The forward models of :class:`DASPModel`.
FORWARD_MODELS = ("latent", "residual")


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


def _mlp(in_dim: int, hidden_dim: int, out_dim: int) -> tuple[nn.Sequential, nn.Linear]:
    """Two hidden ReLU layers (the paper's appendix table) and a separate output layer."""
    hidden = nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, hidden_dim), nn.ReLU())
    return hidden, nn.Linear(hidden_dim, out_dim)


class GaussianHead(nn.Module):
    """An MLP that outputs a diagonal Gaussian (mean and log standard deviation).

    :param in_dim: input size
    :param hidden_dim: width of the two hidden layers
    :param out_dim: size of the Gaussian variable
    """

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int):
        super().__init__()
        self.hidden, self.out = _mlp(in_dim, hidden_dim, 2 * out_dim)

    def forward(self, x: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean, log_std = fp32_output(self.out, self.hidden(x)).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)


def _kl_standard_normal(mean: th.Tensor, log_std: th.Tensor) -> th.Tensor:
    """Closed-form ``KL(N(mean, std^2) || N(0, I))`` of a diagonal Gaussian, summed over dimensions."""
    return 0.5 * (th.exp(2 * log_std) + mean**2 - 1.0).sum(-1) - log_std.sum(-1)


class DASPModel(nn.Module):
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
        if min(obs_dim, action_dim, hidden_dim, self.z_dim) < 1:
            raise ValueError(
                f"DASPModel sizes must be positive: obs_dim={obs_dim}, action_dim={action_dim}, "
                f"hidden_dim={hidden_dim}, z_dim={self.z_dim}"
            )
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

    def set_state_stats(self, mean: th.Tensor, std: th.Tensor) -> None:
        """Set the state normalisation (dataset mean and std).

        :param mean: per-dimension mean
        :param std: per-dimension standard deviation, positive
        """
        self.state_mean.copy_(th.as_tensor(mean, dtype=th.float32))
        self.state_std.copy_(th.as_tensor(std, dtype=th.float32))

    def _normalize(self, obs: th.Tensor) -> th.Tensor:
        return (obs - self.state_mean) / self.state_std

    def _decode(self, z: th.Tensor) -> th.Tensor:
        """Mean of P_phi(s'|z), in normalised units."""
        return fp32_output(self.decoder_out, self.decoder_hidden(z))

    def _nll(self, mean: th.Tensor, target: th.Tensor) -> th.Tensor:
        """``-log P_phi(target | z)`` of the Gaussian decoder (mean from z, learned per-dimension std), summed."""
        log_std = self.decoder_log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        return (0.5 * ((mean - target) * th.exp(-log_std)) ** 2 + log_std + HALF_LOG_2PI).sum(-1)

    @staticmethod
    def _sample(mean: th.Tensor, log_std: th.Tensor) -> th.Tensor:
        return mean + th.exp(log_std) * th.randn_like(mean)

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

    def loss(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """The training loss: batch mean of L_dasp(s, a, s'), the negative variational bound, plus the residual
        forward model's loss when there is one.

        :param obs: states s, raw units
        :param actions: actions a
        :param next_obs: next states s', raw units
        :return: scalar loss
        """
        return self.loss_terms(obs, actions, next_obs).objective.mean()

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
        return next_obs_n * self.state_std + self.state_mean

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

    def score(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor | None = None) -> th.Tensor:
        """The DASP score R(s, a) of ``eq:calculationofscore``: ``-max(L_dasp(s, a, s'_hat), tau)``.

        Higher means the predicted consequence has higher data density (safer). Once the loss is below tau the
        consequence is dense enough and the score is clipped (no gradient): the aim is density above a threshold,
        not maximal likelihood. The gradient flows to ``actions`` (and to ``obs``).

        :param obs: states, raw units
        :param actions: actions
        :param next_obs: next states to score instead of the model's prediction (the true simulator's, say)
        :return: per-sample score, shape (batch,)
        """
        return self.score_from_loss(self.density_loss(obs, actions, next_obs))

    def score_from_loss(self, loss: th.Tensor) -> th.Tensor:
        """The score R = ``-max(L, tau)`` of per-sample losses L from :meth:`density_loss`.

        :param loss: per-sample L_dasp in nats per state dimension
        :return: per-sample score
        """
        if th.isnan(self.tau):
            raise RuntimeError("DASPModel.tau is not set: pretrain the model (DASP.pretrain_dasp) or set_tau() first")
        return -th.clamp(loss, min=self.tau)

    def safety_score(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor | None = None) -> th.Tensor:
        """The safety measure of the paper's validity study (Table 4): mean of exp(R(s, a)) over the batch.

        :param obs: states, raw units
        :param actions: actions
        :param next_obs: next states to score instead of the model's prediction
        :return: scalar in (0, exp(-tau)]
        """
        return th.exp(self.score(obs, actions, next_obs)).mean()

    def set_tau(self, tau: float) -> None:
        """Set the score threshold tau (nats per state dimension).

        :param tau: the threshold
        """
        self.tau.fill_(float(tau))
