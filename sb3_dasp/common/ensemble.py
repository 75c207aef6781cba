"""Critic ensembles with stacked weights: N members computed in one batched matmul per layer."""

from __future__ import annotations

import itertools
import math
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

#: Critics in an ensemble when no number is given: 10, as the RORL and DASP code's hopper settings.
DEFAULT_N_CRITICS = 10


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

    def _per_member(self, x: th.Tensor) -> th.Tensor:
        """:param x: (n_members, batch, in_features), or (batch, in_features) shared by every member
        :return: (n_members, batch, in_features) (a 2-D input expanded, not copied)"""
        return x.expand(self.weight.shape[0], -1, -1) if x.dim() == 2 else x

    def forward(self, x: th.Tensor) -> th.Tensor:
        """:param x: (n_members, batch, in_features), or (batch, in_features) shared by every member"""
        return th.baddbmm(self.bias, self._per_member(x), self.weight)

    def forward_fp32(self, x: th.Tensor) -> th.Tensor:
        """The layer in float32, outside any autocast region, whatever the dtype of ``x`` (for output layers).

        :param x: (n_members, batch, in_features), or (batch, in_features) shared by every member (a network
            with no hidden layer)
        :return: (n_members, batch, out_features), float32
        """
        x = self._per_member(x)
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
        n_critics: int = DEFAULT_N_CRITICS,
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

        :param obs: observations, (batch, ...), shared by every member
        :param actions: actions, (batch, action_dim) shared by every member, or (n_critics, batch, action_dim) one
            set per member (for gradients with respect to each member's own action input)
        :return: (n_critics, batch)
        """
        with th.set_grad_enabled(not self.share_features_extractor and th.is_grad_enabled()):
            features = self.extract_features(obs, self.features_extractor)
        if actions.dim() == 3:
            features = features.expand(actions.shape[0], -1, -1)
        x = th.cat([features, actions], dim=-1)
        for layer in self.hidden:
            x = self.activation(layer(x))
        return self.out.forward_fp32(x).squeeze(-1)
