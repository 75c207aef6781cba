"""The paper's experiments as grids of datasets x configurations for ``benchmarks/run.py``.

Dataset ids follow :func:`sb3_dasp.datasets.recipes.hopper_recipe`: ``<namespace>/hopper/<level>-v0``, the medium
subsets named by their number of transitions (``medium-<n>``, ``n = fraction * size``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from sb3_dasp.datasets.recipes import MIX_RANDOM_RATIOS, SUBSET_FRACTIONS

#: The DASP weights of the paper's alpha study (Table 4).
ALPHA_STUDY = (0.01, 0.05, 0.1, 0.5, 3.0, 10.0, 100.0)

#: The baseline configurations every preset compares DASP with (``td3bc`` needs the ``anchors`` extra).
BASELINES = ("rorl", "sacn", "td3bc")

#: The package's default DASP as a configuration name: the paper's model with the residual forward model at its own
#: weight (``sb3_dasp.dasp.dasp.DASP_ALPHAS``); a name keeps its meaning when the defaults change, so it is spelled
#: out (``benchmarks.common``). On walker2d-medium, where the preset turns the actor term off, ``-a1`` turns it on.
DASP_CONFIG = "dasp-a1-res"

#: The configurations of a preset that names none, and of ``benchmarks/run.py`` without ``--preset``: DASP and
#: the baselines.
DEFAULT_CONFIGS = (DASP_CONFIG, *BASELINES)


@dataclass
class Preset:
    """
    One experiment of the paper.

    :param datasets: Minari dataset ids.
    :param configs: Configuration names of ``benchmarks/run.py``.
    :param oos: Whether to evaluate the final models on OOS-MuJoCo.
    :param description: What the preset reproduces.
    """

    datasets: list[str]
    configs: list[str] = field(default_factory=lambda: list(DEFAULT_CONFIGS))
    oos: bool = False
    description: str = ""


def _hopper(namespace: str, level: str) -> str:
    return f"{namespace}/hopper/{level}-v0"


def make_preset(
    name: str,
    namespace: str = "local",
    size: int = 1_000_000,
    random_ratios: tuple[float, ...] = MIX_RANDOM_RATIOS,
    subset_fractions: tuple[float, ...] = SUBSET_FRACTIONS,
) -> Preset:
    """
    The grid of one of the paper's experiments on the Hopper-v5 datasets of ``hopper_recipe``.

    :param name: ``"standard"`` (Table 1), ``"oos"`` (Table 2), ``"mixes"`` (section 5.3), ``"sizes"``
        (section 5.4) or ``"alpha"`` (Table 4).
    :param namespace: Minari namespace the recipe wrote the datasets in.
    :param size: ``size`` the recipe was run with (names the medium subsets).
    :param random_ratios: ``random_ratios`` the recipe was run with (names the mixes).
    :param subset_fractions: ``subset_fractions`` the recipe was run with.
    :return: The preset.
    """
    if name == "standard":
        levels = ["random", "medium", "expert", "medium-expert", "medium-replay"]
        return Preset([_hopper(namespace, level) for level in levels], description="Table 1: standard datasets")
    if name == "oos":
        return Preset(
            [_hopper(namespace, "medium")],
            [DASP_CONFIG.replace("dasp", "dasp-oos", 1), "rorl-oos", "sacn", "td3bc"],
            oos=True,
            description="Table 2: OOS-MuJoCo on medium, with the authors' perturbed-benchmark settings",
        )
    if name == "mixes":
        levels = [f"expert-random{round(100 * ratio)}" for ratio in random_ratios]
        return Preset([_hopper(namespace, level) for level in levels], description="Section 5.3: expert+random")
    if name == "sizes":
        levels = [f"medium-{round(fraction * size)}" for fraction in subset_fractions]
        return Preset([_hopper(namespace, level) for level in levels], description="Section 5.4: medium subsets")
    if name == "alpha":
        return Preset(
            [_hopper(namespace, "medium")],
            [f"dasp-a{alpha:g}-res" for alpha in ALPHA_STUDY],  # the default model's weight
            description="Table 4: DASP weight alpha on medium",
        )
    raise ValueError(f"Unknown preset {name!r}: use one of {PRESETS}")


PRESETS = ("standard", "oos", "mixes", "sizes", "alpha")
