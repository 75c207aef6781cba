"""Actions between an environment's Box bounds and [-1, 1], the range SB3's off-policy algorithms store in their
buffers and train their tanh actors and critics on (``policy.scale_action`` and ``policy.unscale_action``)."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces


def _is_unit_box(space: spaces.Box) -> bool:
    """Whether the bounds are already [-1, 1] in every dimension, where both maps are the identity."""
    return bool(np.all(space.low == -1) and np.all(space.high == 1))


def scale_actions(actions: np.ndarray, space: spaces.Box) -> np.ndarray:
    """Env actions to [-1, 1], as SB3's ``scale_action``; for bounds of [-1, 1] the array itself, so that those
    datasets keep their exact values.

    :param actions: actions in the env's bounds, shape ``(..., *space.shape)``
    :param space: the env's action space, with finite bounds
    :return: the actions in [-1, 1] (float32 for float32 input)
    """
    if _is_unit_box(space):
        return actions
    return (2.0 * ((actions - space.low) / (space.high - space.low)) - 1.0).astype(actions.dtype)


def unscale_actions(actions: np.ndarray, space: spaces.Box) -> np.ndarray:
    """Actions in [-1, 1] to the env's bounds, as SB3's ``unscale_action``; for bounds of [-1, 1] the array itself.

    :param actions: actions in [-1, 1], shape ``(..., *space.shape)``
    :param space: the env's action space, with finite bounds
    :return: the actions in the env's bounds
    """
    if _is_unit_box(space):
        return actions
    return (space.low + 0.5 * (actions + 1.0) * (space.high - space.low)).astype(actions.dtype)
