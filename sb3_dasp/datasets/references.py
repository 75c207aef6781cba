"""The environments datasets are built in: the check of an environment id and D4RL's reference scores.

:data:`D4RL_REF_SCORES` is the package's only copy of D4RL's reference returns: the builders write them into a
dataset's metadata through :func:`env_reference_scores`, and the evaluation reads them back from there.
"""

from __future__ import annotations

import math

import gymnasium as gym

#: D4RL's reference returns (random, expert) per environment name, used when none are given.
D4RL_REF_SCORES: dict[str, tuple[float, float]] = {
    "Hopper": (-20.272305, 3234.3),
    "HalfCheetah": (-280.178953, 12135.0),
    "Walker2d": (1.629008, 4592.3),
    "Ant": (-325.6, 3879.7),
}


def check_env_id(env_id: str) -> None:
    """
    Raise a clear error if ``env_id`` is not a registered Gymnasium environment.

    :param env_id: Gymnasium environment id.
    """
    if env_id not in gym.registry:
        raise ValueError(
            f"Unknown environment id {env_id!r}: use a registered Gymnasium id such as 'Hopper-v5' "
            "(see gymnasium.pprint_registry())."
        )


def check_reference_scores(ref_min_score: float, ref_max_score: float) -> None:
    """Refuse reference returns that cannot normalise a score: not finite numbers, or a random-policy return at
    or above the expert's.

    :param ref_min_score: return of a random policy (score 0)
    :param ref_max_score: return of an expert policy (score 100)
    :raises ValueError: naming both
    """
    both = f"ref_min_score={ref_min_score!r} and ref_max_score={ref_max_score!r}"
    try:
        finite = math.isfinite(ref_min_score) and math.isfinite(ref_max_score)
    except TypeError:
        finite = False
    if not finite:
        raise ValueError(f"{both} must be finite numbers: the random and the expert policy's returns")
    if ref_min_score >= ref_max_score:
        raise ValueError(f"{both}: the random policy's return (score 0) must be below the expert's (score 100)")


def env_reference_scores(
    env_id: str = "Hopper-v5", ref_min_score: float | None = None, ref_max_score: float | None = None
) -> tuple[float | None, float | None, str]:
    """
    Reference returns of an environment id for :func:`minari.get_normalized_score` (for a dataset's metadata).

    :param env_id: Gymnasium environment id (registered).
    :param ref_min_score: Return of a random policy; give it with ``ref_max_score`` or not at all.
    :param ref_max_score: Return of an expert policy.
    :return: ``(ref_min_score, ref_max_score, source)``: the given scores (source ``"given"``), else D4RL's for
        a known environment name (source ``"D4RL <name>"``), else ``(None, None, "none")``.
    """
    check_env_id(env_id)  # a misspelt id would find no references and say nothing
    if (ref_min_score is None) != (ref_max_score is None):
        raise ValueError(
            f"Got ref_min_score={ref_min_score} and ref_max_score={ref_max_score}: give both or neither "
            "(neither uses D4RL's references for Hopper, HalfCheetah, Walker2d and Ant)."
        )
    if ref_min_score is not None and ref_max_score is not None:
        check_reference_scores(ref_min_score, ref_max_score)
        return float(ref_min_score), float(ref_max_score), "given"
    # the name without namespace and version: "Hopper" for "Hopper-v5"
    name = gym.envs.registration.parse_env_id(env_id)[1]
    if name in D4RL_REF_SCORES:
        return *D4RL_REF_SCORES[name], f"D4RL {name}"
    return None, None, "none"
