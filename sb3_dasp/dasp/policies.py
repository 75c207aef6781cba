"""DASP policy: the offline SAC policy (actor and critic ensemble) with the DASP model."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from sb3_dasp.common.policies import NormalizedFlattenExtractor, OfflineSACPolicy
from sb3_dasp.dasp.density import DASPModel


class DASPPolicy(OfflineSACPolicy):
    """
    Policy of DASP: the offline SAC actor and critic ensemble, and the DASP model (:class:`DASPModel`) with its own
    optimizer. The DASP model is part of the policy, so it is saved with it and restored exactly by ``load``.

    :param observation_space: observation space
    :param action_space: action space
    :param lr_schedule: learning rate schedule (could be constant)
    :param net_arch: hidden layers of actor and critics (None: three of 256)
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
        # drawn from a fork of the random stream, which then goes on as for RORL's policy: with its terms off,
        # DASP trains exactly as RORL does
        with th.random.fork_rng(devices=[]):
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


MlpPolicy = DASPPolicy
