"""DASP policy: SB3's squashed-Gaussian SAC actor, a vectorised critic ensemble and the DASP model."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import Actor, SACPolicy
from torch import nn

from sb3_dasp.common import fp32_output
from sb3_dasp.dasp.density import HALF_LOG_2PI, DASPModel


class NormalizedFlattenExtractor(FlattenExtractor):
    """Flatten, then normalise observations with fixed dataset statistics (identity until they are set).

    The statistics are buffers, so they travel in the saved policy and a loaded policy normalises raw env
    observations exactly as during training.

    :param observation_space: the observation space
    """

    def __init__(self, observation_space: spaces.Space):
        super().__init__(observation_space)
        self.register_buffer("obs_mean", th.zeros(self.features_dim))
        self.register_buffer("obs_std", th.ones(self.features_dim))

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return (self.flatten(observations) - self.obs_mean) / self.obs_std


class DASPActor(Actor):
    """SB3's SAC actor whose output heads run in float32 under mixed precision, and whose training-time sampling
    computes SB3's squashed Gaussian directly."""

    def get_action_dist_params(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor, dict[str, th.Tensor]]:
        if self.use_sde:
            return super().get_action_dist_params(obs)
        latent_pi = self.latent_pi(self.extract_features(obs, self.features_extractor))
        log_std = th.clamp(fp32_output(self.log_std, latent_pi), -20, 2)  # SB3's LOG_STD_MIN, LOG_STD_MAX
        return fp32_output(self.mu, latent_pi), log_std, {}

    def action_log_prob(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        """Reparametrised actions ``tanh(mean + std * noise)`` and their log-probability, as SB3's
        ``SquashedDiagGaussianDistribution`` gives them (same noise draw, same tanh correction and epsilon).

        SB3 goes through a validated ``torch.distributions.Normal`` and recovers the noise as
        ``(u - mean) / std`` for the log-density; here the noise enters it directly. That is the same value up to
        rounding, in fewer operators and without the distribution's argument checks.

        :param obs: observations
        :return: actions in [-1, 1] and their log-probability, shape (batch,)
        """
        if self.use_sde:
            return super().action_log_prob(obs)
        mean, log_std, _ = self.get_action_dist_params(obs)
        noise = th.randn_like(mean)
        actions = th.tanh(mean + th.exp(log_std) * noise)
        log_prob = (
            -0.5 * noise.square() - log_std - HALF_LOG_2PI - th.log(1 - actions.square() + self.action_dist.epsilon)
        )
        return actions, log_prob.sum(dim=-1)


class _Float32EnsembleHead(th.autograd.Function):
    """``baddbmm(bias, x, weight)`` in float32 for low-precision activations ``x`` (a width-1 output layer).

    Autograd's own graph for ``baddbmm(bias, x.float(), weight)`` runs the width-1 input gradient as a slow
    outer-product matmul in float32 and casts it; here it is one broadcast product in ``x``'s dtype, and the
    float32 copy of ``x`` made for the forward pass serves the weight gradient.
    """

    @staticmethod
    def forward(ctx: Any, x: th.Tensor, weight: th.Tensor, bias: th.Tensor) -> th.Tensor:
        x32 = x.float()
        ctx.save_for_backward(x32, weight)
        ctx.x_dtype = x.dtype
        return th.baddbmm(bias, x32, weight)

    @staticmethod
    def backward(ctx: Any, grad: th.Tensor) -> tuple[th.Tensor | None, ...]:
        x32, weight = ctx.saved_tensors
        grad_x = None
        if ctx.needs_input_grad[0]:
            grad_x, weight_t = grad.to(ctx.x_dtype), weight.transpose(1, 2).to(ctx.x_dtype)
            grad_x = grad_x * weight_t if weight.shape[-1] == 1 else th.bmm(grad_x, weight_t)
        grad_weight = th.bmm(x32.transpose(1, 2), grad) if ctx.needs_input_grad[1] else None
        grad_bias = grad.sum(1, keepdim=True) if ctx.needs_input_grad[2] else None
        return grad_x, grad_weight, grad_bias


class EnsembleLinear(nn.Module):
    """``n_members`` independent linear layers with stacked weights, applied in one batched matmul.

    Initialised like ``nn.Linear`` (uniform in +-1/sqrt(in_features)), member by member.

    :param n_members: ensemble size
    :param in_features: input size
    :param out_features: output size
    """

    def __init__(self, n_members: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(th.empty(n_members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: th.Tensor) -> th.Tensor:
        """:param x: (n_members, batch, in_features), or (batch, in_features) shared by every member"""
        if x.dim() == 2:
            x = x.expand(self.weight.shape[0], -1, -1)
        return th.baddbmm(self.bias, x, self.weight)

    def forward_fp32(self, x: th.Tensor) -> th.Tensor:
        """The layer in float32, outside any autocast region, whatever the dtype of ``x`` (for output layers)."""
        with th.autocast(device_type=x.device.type, enabled=False):
            if x.dtype == th.float32:
                return th.baddbmm(self.bias, x, self.weight)
            return _Float32EnsembleHead.apply(x, self.weight, self.bias)


class VectorizedCritic(BaseModel):
    """
    An ensemble of N Q-networks computed together: weights stacked per member, one batched matmul per layer.

    :param observation_space: observation space
    :param action_space: action space
    :param net_arch: hidden layer sizes of each member
    :param features_extractor: features extractor
    :param features_dim: size of the extracted features
    :param activation_fn: activation after each hidden layer
    :param normalize_images: whether to divide images by 255
    :param n_critics: number of ensemble members
    :param share_features_extractor: whether the features extractor is shared with the actor (then it gets no
        gradient from the critic loss)
    """

    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 10,
        share_features_extractor: bool = False,
    ):
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        if n_critics < 1:
            raise ValueError(f"n_critics={n_critics} must be at least 1")
        self.n_critics = n_critics
        self.share_features_extractor = share_features_extractor
        sizes = [features_dim + get_action_dim(action_space), *net_arch]
        self.hidden = nn.ModuleList(EnsembleLinear(n_critics, i, o) for i, o in itertools.pairwise(sizes))
        self.out = EnsembleLinear(n_critics, sizes[-1], 1)
        self.activation = activation_fn()

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q-values of every member.

        :param obs: observations, (batch, ...)
        :param actions: actions, (batch, action_dim)
        :return: (n_critics, batch)
        """
        with th.set_grad_enabled(not self.share_features_extractor and th.is_grad_enabled()):
            features = self.extract_features(obs, self.features_extractor)
        x = th.cat([features, actions], dim=1)
        for layer in self.hidden:
            x = self.activation(layer(x))
        return self.out.forward_fp32(x).squeeze(-1)


class DASPPolicy(SACPolicy):
    """
    Policy of DASP: SB3's SAC actor, a vectorised ensemble of ``n_critics`` Q-networks (targets and actor take the
    min over members), and the DASP model (:class:`DASPModel`) with its own optimizer. The DASP model is part of
    the policy, so it is saved with it and restored exactly by ``load``.

    :param observation_space: observation space
    :param action_space: action space
    :param lr_schedule: learning rate schedule (could be constant)
    :param net_arch: hidden layers of actor and critics (default two of 256, the paper's appendix)
    :param activation_fn: activation function
    :param use_sde: whether to use generalised state-dependent exploration
    :param log_std_init: initial log std (gSDE only)
    :param use_expln: use ``expln()`` instead of ``exp()`` for a positive std (gSDE only)
    :param clip_mean: clip the mean output when using gSDE
    :param features_extractor_class: features extractor (default: flatten and normalise with dataset statistics)
    :param features_extractor_kwargs: keyword arguments of the features extractor
    :param normalize_images: whether to divide images by 255
    :param optimizer_class: optimizer of actor, critics and DASP model
    :param optimizer_kwargs: its keyword arguments besides the learning rate (default: fused Adam)
    :param n_critics: number of critics in the ensemble
    :param share_features_extractor: whether actor and critics share the features extractor
    :param dasp_hidden_dim: width of the DASP model's hidden layers
    :param dasp_z_dim: size of the DASP model's latent code (None: twice the action size)
    :param dasp_forward_model: the DASP model's forward model, ``"latent"`` (the paper) or ``"residual"``
        (see :class:`DASPModel`)
    :param dasp_learning_rate: learning rate of the DASP model
    """

    critic: VectorizedCritic
    critic_target: VectorizedCritic
    actor: DASPActor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        use_sde: bool = False,
        log_std_init: float = -3,
        use_expln: bool = False,
        clip_mean: float = 2.0,
        features_extractor_class: type[BaseFeaturesExtractor] = NormalizedFlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 10,
        share_features_extractor: bool = False,
        dasp_hidden_dim: int = 256,
        dasp_z_dim: int | None = None,
        dasp_forward_model: str = "latent",
        dasp_learning_rate: float = 3e-4,
    ):
        if optimizer_kwargs is None and optimizer_class is th.optim.Adam:
            optimizer_kwargs = {"fused": True}
        self.dasp_hidden_dim, self.dasp_z_dim, self.dasp_learning_rate = dasp_hidden_dim, dasp_z_dim, dasp_learning_rate
        self.dasp_forward_model = dasp_forward_model
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            use_sde=use_sde,
            log_std_init=log_std_init,
            use_expln=use_expln,
            clip_mean=clip_mean,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            n_critics=n_critics,
            share_features_extractor=share_features_extractor,
        )

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        obs_dim = int(np.prod(self.observation_space.shape))
        self.dasp_model = DASPModel(
            obs_dim,
            get_action_dim(self.action_space),
            hidden_dim=self.dasp_hidden_dim,
            z_dim=self.dasp_z_dim,
            forward_model=self.dasp_forward_model,
        ).to(self.device)
        self.dasp_model.optimizer = self.optimizer_class(  # type: ignore[assignment]
            self.dasp_model.parameters(), lr=self.dasp_learning_rate, **self.optimizer_kwargs
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dasp_hidden_dim=self.dasp_hidden_dim,
            dasp_z_dim=self.dasp_z_dim,
            dasp_forward_model=self.dasp_forward_model,
            dasp_learning_rate=self.dasp_learning_rate,
        )
        return data

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> DASPActor:
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, features_extractor)
        return DASPActor(**actor_kwargs).to(self.device)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> VectorizedCritic:  # type: ignore[override]
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return VectorizedCritic(**critic_kwargs).to(self.device)

    def set_observation_stats(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Normalise the observations of actor and critics with these statistics (dataset mean and std).

        :param mean: per-dimension mean
        :param std: per-dimension standard deviation, positive
        """
        for module in self.modules():
            if isinstance(module, NormalizedFlattenExtractor):
                module.obs_mean.copy_(th.as_tensor(mean, dtype=th.float32))
                module.obs_std.copy_(th.as_tensor(std, dtype=th.float32))


MlpPolicy = DASPPolicy
