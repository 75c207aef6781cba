"""The DASP model of the authors' code (``dasp_model/vae.py``), :class:`AuthorsDASPModel`: a VAE of next states
whose code is also predicted from (s, a), scored by the auto-encoding loss of the predicted next state."""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import torch as th

from sb3_dasp.common.torch_utils import fp32_output
from sb3_dasp.common.validation import check_bool, check_number
from sb3_dasp.dasp.density import BaseDASPModel, GaussianHead, kl_standard_normal, mlp

#: The clamp of q_psi's log std in the authors' code.
AUTHORS_LOG_STD_MIN, AUTHORS_LOG_STD_MAX = -4.0, 15.0
#: The KL weight beta of the authors' model. Their code builds its VAE as ``VAE(obs_dim, action_dim, 2 * action_dim,
#: max_action, device)``, whose fourth parameter is beta: beta is the action bound, 1 on the MuJoCo tasks.
AUTHORS_BETA = 1.0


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
    #: Width of the hidden layers when none is given (the authors' code's)
    DEFAULT_HIDDEN_DIM: ClassVar[int] = 750
    pretrained: th.Tensor

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_dim: int = DEFAULT_HIDDEN_DIM,
        z_dim: int | None = None,
        beta: float = AUTHORS_BETA,
        normalize_states: bool = True,
    ):
        super().__init__()
        check_bool("normalize_states", normalize_states)
        self.normalize_states = normalize_states
        self.obs_dim, self.action_dim, self.hidden_dim = obs_dim, action_dim, hidden_dim
        self.z_dim = 2 * action_dim if z_dim is None else z_dim
        self._check_sizes()
        check_number("beta", beta, 0.0)
        self.beta = float(beta)
        self.q_psi = GaussianHead(obs_dim, hidden_dim, self.z_dim, (AUTHORS_LOG_STD_MIN, AUTHORS_LOG_STD_MAX))
        self.q_theta_hidden, self.q_theta_out = mlp(obs_dim + action_dim, hidden_dim, self.z_dim)
        self.decoder_hidden, self.decoder_out = mlp(self.z_dim, hidden_dim, obs_dim)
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
        kl = self.beta * kl_standard_normal(mean, log_std) / self.z_dim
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
