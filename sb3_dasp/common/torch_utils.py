"""Small torch helpers shared by the policies, the DASP model and the training loops."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch as th
from torch import nn

HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


@contextlib.contextmanager
def frozen(*modules: nn.Module) -> Iterator[None]:
    """Stop gradients to the parameters of ``modules`` inside the block, not to their inputs.

    A loss whose gradient is only wanted for its inputs (the actor's actions through the critics, say) then skips
    the weight-gradient matmuls of those modules altogether.

    :param modules: modules whose parameters get no gradient inside the block
    """
    params = [p for module in modules for p in module.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


def fp32_output(layer: nn.Module, x: th.Tensor) -> th.Tensor:
    """Apply an output layer in float32, outside any autocast region (outputs, targets and losses stay fp32).

    :param layer: the output layer
    :param x: its input, of any floating dtype
    :return: the float32 output
    """
    with th.autocast(device_type=x.device.type, enabled=False):
        return layer(x.float())


def kl_diag_normal(mean_p: th.Tensor, log_std_p: th.Tensor, mean_q: th.Tensor, log_std_q: th.Tensor) -> th.Tensor:
    """Closed-form ``KL(N(mean_p, std_p^2) || N(mean_q, std_q^2))`` of diagonal Gaussians, summed over the last
    dimension.

    :param mean_p: the first Gaussian's mean, (..., dim)
    :param log_std_p: its log standard deviation
    :param mean_q: the second Gaussian's mean, broadcastable to ``mean_p``
    :param log_std_q: its log standard deviation
    :return: the KL, (...)
    """
    var_ratio = th.exp(2 * (log_std_p - log_std_q))
    mahalanobis = ((mean_p - mean_q) * th.exp(-log_std_q)) ** 2
    return 0.5 * (var_ratio + mahalanobis - 1.0).sum(-1) + (log_std_q - log_std_p).sum(-1)


def perturb(obs: th.Tensor, num_samples: int, eps: float, scale: th.Tensor | float = 1.0) -> th.Tensor:
    """States perturbed uniformly in the L-infinity ball of radius ``eps * scale``, RORL's way: ``num_samples``
    offsets are drawn once and the same offsets are added to every state of the batch.

    :param obs: states, shape (batch, obs_dim)
    :param num_samples: number K of perturbations per state
    :param eps: radius of the ball
    :param scale: per-dimension scale of the radius (the dataset's state std when inputs are normalised)
    :return: perturbed states, shape (K * batch, obs_dim), perturbation-major: rows ``k * batch + i``
    """
    offsets = 2 * eps * scale * (th.rand(num_samples, obs.shape[-1], device=obs.device) - 0.5)
    return (obs.unsqueeze(0) + offsets.unsqueeze(1)).reshape(-1, obs.shape[-1])


def random_states(device: th.device) -> dict[str, Any]:
    """The global random streams training draws from: torch's (and CUDA's, on a CUDA device) and NumPy's (SB3's
    replay buffer samples with it).

    :param device: the model's device
    :return: the states, for :func:`set_random_states`
    """
    states: dict[str, Any] = {"torch": th.get_rng_state(), "numpy": np.random.get_state()}
    if device.type == "cuda":
        states["cuda"] = th.cuda.get_rng_state_all()
    return states


def set_random_states(states: dict[str, Any]) -> None:
    """Put the global random streams back where :func:`random_states` found them (CUDA's only where CUDA is
    available).

    :param states: what :func:`random_states` returned
    """
    th.set_rng_state(states["torch"])
    np.random.set_state(states["numpy"])
    if "cuda" in states and th.cuda.is_available():
        th.cuda.set_rng_state_all(states["cuda"])
