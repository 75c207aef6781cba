"""EDAC: SAC-N with a gradient-diversity term that spreads the critics' action gradients (An et al., 2021)."""

from __future__ import annotations

from typing import Any

import torch as th
from minari import MinariDataset
from stable_baselines3.common.type_aliases import GymEnv

from sb3_dasp.common.ensemble import DEFAULT_N_CRITICS
from sb3_dasp.common.policies import OfflineSACPolicy
from sb3_dasp.common.precision import full_precision
from sb3_dasp.common.validation import check_number
from sb3_dasp.sac_n.sac_n import SACN, LossTerms, TrainBatch

#: Added to the norm of each action gradient before normalising it (CORL's value).
GRADIENT_NORM_EPS = 1e-10


class EDAC(SACN):
    """
    EDAC (An et al., "Uncertainty-Based Offline Reinforcement Learning with Diversified Q-Ensemble", 2021): SAC-N
    whose critic loss adds ``eta`` times the pairwise cosine similarities of the members' action gradients
    ``grad_a Q_i(s, a)`` at the dataset's (s, a), summed over pairs i != j and divided by N - 1 (CORL's form), which
    lets a small ensemble be as pessimistic as a large one.

    :param policy: the policy model (``"MlpPolicy"``)
    :param env: the environment, for evaluation and spaces; None recovers it from the dataset
    :param dataset: a Minari dataset id, a ``MinariDataset``, or None (when loading)
    :param eta: weight of the gradient-diversity term (0: SAC-N); needs ``n_critics >= 2`` when positive
    :param kwargs: the other arguments of :class:`~sb3_dasp.sac_n.SACN` (``n_critics``, ``learning_rate``, ...)
    """

    def __init__(
        self,
        policy: str | type[OfflineSACPolicy] = "MlpPolicy",
        env: GymEnv | str | None = None,
        dataset: str | MinariDataset | None = None,
        *,
        eta: float = 1.0,
        **kwargs: Any,
    ):
        check_number("eta", eta, 0.0)
        check_number("n_critics", kwargs.get("n_critics", DEFAULT_N_CRITICS), 1, integer=True)
        if eta > 0 and kwargs.get("n_critics", DEFAULT_N_CRITICS) < 2:
            raise ValueError(f"EDAC's diversity term compares critics: n_critics={kwargs['n_critics']} must be >= 2")
        self.eta = eta
        super().__init__(policy, env, dataset, **kwargs)

    def compute_critic_loss(self, batch: TrainBatch) -> LossTerms:
        """SAC-N's ``td`` term and EDAC's ``diversity`` term.

        :param batch: the step's batch
        :return: the named terms
        """
        terms = super().compute_critic_loss(batch)
        if self.eta > 0:
            terms["diversity"] = self.eta * self._diversity_loss(batch)
        return terms

    def _diversity_loss(self, batch: TrainBatch) -> th.Tensor:
        """Mean over the batch of the summed pairwise cosine similarities of the members' action gradients at the
        dataset's (s, a), divided by N - 1.

        :param batch: the step's batch
        :return: the scalar loss (before ``eta``)
        """
        n_critics = self.n_critics
        actions = batch.data.actions.unsqueeze(0).repeat(n_critics, 1, 1).requires_grad_(True)
        q_values = self.critic(batch.data.observations, actions)
        (gradients,) = th.autograd.grad(q_values.sum(), actions, create_graph=True)
        with full_precision(self.device):  # the sum of N^2 similarities less its diagonal (N) would lose bf16 bits
            gradients = gradients.float()
            gradients = gradients / (gradients.norm(dim=-1, keepdim=True) + GRADIENT_NORM_EPS)
            gradients = gradients.transpose(0, 1)  # (batch, members, action_dim)
            similarity = gradients @ gradients.transpose(1, 2)
            off_diagonal = similarity.sum(dim=(1, 2)) - similarity.diagonal(dim1=1, dim2=2).sum(dim=-1)
            return off_diagonal.mean() / (n_critics - 1)
