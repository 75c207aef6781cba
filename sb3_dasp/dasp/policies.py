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

from sb3_dasp.common.ensemble import DEFAULT_N_CRITICS
from sb3_dasp.common.policies import (
    DEFAULT_LOG_STD_BOUNDS,
    GSDE_ONLY_DEFAULTS,
    NormalizedFlattenExtractor,
    OfflineSACPolicy,
)
from sb3_dasp.common.validation import check_bool, check_choice, check_number
from sb3_dasp.dasp.authors_model import AUTHORS_BETA, AuthorsDASPModel
from sb3_dasp.dasp.density import DASP_MODELS, DEFAULT_FORWARD_MODEL, FORWARD_MODELS, BaseDASPModel, DASPModel

#: Width of the DASP model's hidden layers when ``dasp_hidden_dim`` is not given, per ``dasp_model``.
DEFAULT_HIDDEN_DIM = {"paper": DASPModel.DEFAULT_HIDDEN_DIM, "authors": AuthorsDASPModel.DEFAULT_HIDDEN_DIM}
#: Learning rate of the DASP model when ``dasp_learning_rate`` is not given, per ``dasp_model`` (the authors' 1e-4).
DEFAULT_LEARNING_RATE = {"paper": 3e-4, "authors": 1e-4}


class DASPPolicy(OfflineSACPolicy):
    """
    Policy of DASP: the offline SAC actor and critic ensemble, and the DASP model with its own optimizer: the
    paper's (:class:`~sb3_dasp.dasp.density.DASPModel`, ``dasp_model="paper"``) or the authors' code's
    (:class:`~sb3_dasp.dasp.authors_model.AuthorsDASPModel`, ``dasp_model="authors"``). The DASP model is part of the
    policy, so it is saved with it and restored exactly by ``load``.

    :param observation_space: observation space
    :param action_space: action space
    :param lr_schedule: learning rate schedule (could be constant)
    :param net_arch: hidden layers of actor and critics (None: three of 256)
    :param activation_fn: activation function
    :param use_sde: must be False (SB3 passes it): offline training makes no rollouts to explore in
    :param log_std_init: initial log std (gSDE only, as in SB3: unused; another value is warned about)
    :param use_expln: use ``expln()`` instead of ``exp()`` for a positive std (gSDE only, as in SB3: unused; another
        value is warned about)
    :param clip_mean: clip the mean output when using gSDE (as in SB3: unused without it; another value is warned
        about)
    :param features_extractor_class: features extractor (default: flatten and normalise with dataset statistics)
    :param features_extractor_kwargs: keyword arguments of the features extractor
    :param normalize_images: whether to divide images by 255
    :param optimizer_class: optimizer of actor, critics and DASP model
    :param optimizer_kwargs: its keyword arguments besides the learning rate (default: fused Adam)
    :param n_critics: number of critics in the ensemble
    :param share_features_extractor: whether actor and critics share the features extractor
    :param log_std_bounds: ``(min, max)`` the actor's log std is clamped to (see
        :class:`~sb3_dasp.common.policies.OfflineSACPolicy`)
    :param weight_init: how actor and critics are initialised (see
        :class:`~sb3_dasp.common.policies.OfflineSACPolicy`); the DASP model keeps its own initialisation
    :param dasp_model: which DASP model, ``"paper"`` (:class:`~sb3_dasp.dasp.density.DASPModel`) or ``"authors"``
        (:class:`~sb3_dasp.dasp.authors_model.AuthorsDASPModel`)
    :param dasp_hidden_dim: width of the DASP model's hidden layers (None: 256 for the paper's model, 750 for the
        authors')
    :param dasp_z_dim: size of the DASP model's latent code (None: twice the action size)
    :param dasp_forward_model: the paper's model's forward model, ``"residual"`` or ``"latent"`` (the paper's; see
        :class:`~sb3_dasp.dasp.density.DASPModel`); None: ``"residual"`` for the paper's model, whose score passes
        the validity study only with it, and ``"latent"`` for the authors' model, which has its own latent forward
        model and takes no other
    :param dasp_learning_rate: learning rate of the DASP model (None: 3e-4 for the paper's model, the authors'
        1e-4 for theirs)
    :param dasp_beta: weight of the KL term of the authors' model (None:
        :data:`~sb3_dasp.dasp.authors_model.AUTHORS_BETA`, 1, as in their code); the paper's model takes none
    :param dasp_normalize_states: whether the authors' model normalises states with the dataset's mean and std
        (False: raw states, as their code); the paper's model always normalises
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        use_sde: bool = False,
        log_std_init: float = GSDE_ONLY_DEFAULTS["log_std_init"],
        use_expln: bool = GSDE_ONLY_DEFAULTS["use_expln"],
        clip_mean: float = GSDE_ONLY_DEFAULTS["clip_mean"],
        features_extractor_class: type[BaseFeaturesExtractor] = NormalizedFlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = DEFAULT_N_CRITICS,
        share_features_extractor: bool = False,
        log_std_bounds: tuple[float, float] = DEFAULT_LOG_STD_BOUNDS,
        weight_init: str = "pytorch",
        dasp_model: str = "paper",
        dasp_hidden_dim: int | None = None,
        dasp_z_dim: int | None = None,
        dasp_forward_model: str | None = None,
        dasp_learning_rate: float | None = None,
        dasp_beta: float | None = None,
        dasp_normalize_states: bool = True,
    ):
        check_choice("dasp_model", dasp_model, DASP_MODELS)
        if dasp_forward_model is not None:  # checked under the name passed
            check_choice("dasp_forward_model", dasp_forward_model, FORWARD_MODELS)
        if dasp_model == "authors" and dasp_forward_model not in (None, "latent"):
            raise ValueError(
                f"dasp_forward_model={dasp_forward_model!r} is for the paper's DASP model: the authors' model "
                "predicts s' with its own latent forward model (leave dasp_forward_model out)"
            )
        if dasp_model == "paper" and dasp_beta is not None:
            raise ValueError(f"dasp_beta={dasp_beta} is the KL weight of the authors' model: pass dasp_model='authors'")
        check_bool("dasp_normalize_states", dasp_normalize_states)
        if dasp_model == "paper" and not dasp_normalize_states:
            raise ValueError("dasp_normalize_states=False is for the authors' model: the paper's always normalises")
        # checked here, under the names users pass (the DASP models check them again as hidden_dim, ...)
        for name, value in (("dasp_hidden_dim", dasp_hidden_dim), ("dasp_z_dim", dasp_z_dim)):
            if value is not None:
                check_number(name, value, 1, integer=True)
        if dasp_learning_rate is not None:
            check_number("dasp_learning_rate", dasp_learning_rate, 0.0, low_open=True)
        if dasp_beta is not None:
            check_number("dasp_beta", dasp_beta, 0.0)
        # the variant's defaults fill in what is not given, so the saved constructor parameters are explicit
        self.dasp_model_kind = dasp_model
        self.dasp_hidden_dim = DEFAULT_HIDDEN_DIM[dasp_model] if dasp_hidden_dim is None else dasp_hidden_dim
        self.dasp_z_dim = dasp_z_dim
        if dasp_forward_model is None:
            dasp_forward_model = "latent" if dasp_model == "authors" else DEFAULT_FORWARD_MODEL
        self.dasp_forward_model = dasp_forward_model
        self.dasp_learning_rate = (
            DEFAULT_LEARNING_RATE[dasp_model] if dasp_learning_rate is None else dasp_learning_rate
        )
        self.dasp_beta = AUTHORS_BETA if dasp_model == "authors" and dasp_beta is None else dasp_beta
        self.dasp_normalize_states = dasp_normalize_states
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
            log_std_bounds=log_std_bounds,
            weight_init=weight_init,
        )

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        assert self.observation_space.shape is not None  # a flat Box, checked against the dataset
        obs_dim = int(np.prod(self.observation_space.shape))
        # drawn from a fork of the random stream, which then goes on as for RORL's policy: with its terms off,
        # DASP trains exactly as RORL does
        with th.random.fork_rng(devices=[]):
            self.dasp_model = self._make_dasp_model(obs_dim, get_action_dim(self.action_space)).to(self.device)
        # SB3 types optimizer_class as the base Optimizer, whose constructor takes no learning rate
        self.dasp_model.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.dasp_model.parameters(), lr=self.dasp_learning_rate, **self.optimizer_kwargs
        )

    @property
    def dasp_variant(self) -> str:
        """Which of the three DASP models this is: ``"authors"``, or the paper's with its forward model,
        ``"residual"`` or ``"latent"`` (the keys of :data:`~sb3_dasp.dasp.dasp.DASP_ALPHAS`)."""
        return "authors" if self.dasp_model_kind == "authors" else self.dasp_forward_model

    def _make_dasp_model(self, obs_dim: int, action_dim: int) -> BaseDASPModel:
        """The DASP model that ``dasp_model`` names, with the policy's sizes.

        :param obs_dim: state size
        :param action_dim: action size
        :return: the (untrained) model
        """
        if self.dasp_model_kind == "authors":
            assert self.dasp_beta is not None
            return AuthorsDASPModel(
                obs_dim,
                action_dim,
                hidden_dim=self.dasp_hidden_dim,
                z_dim=self.dasp_z_dim,
                beta=self.dasp_beta,
                normalize_states=self.dasp_normalize_states,
            )
        return DASPModel(
            obs_dim,
            action_dim,
            hidden_dim=self.dasp_hidden_dim,
            z_dim=self.dasp_z_dim,
            forward_model=self.dasp_forward_model,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dasp_model=self.dasp_model_kind,
            dasp_hidden_dim=self.dasp_hidden_dim,
            dasp_z_dim=self.dasp_z_dim,
            dasp_forward_model=self.dasp_forward_model,
            dasp_learning_rate=self.dasp_learning_rate,
            dasp_beta=self.dasp_beta,
            dasp_normalize_states=self.dasp_normalize_states,
        )
        return data


MlpPolicy = DASPPolicy
