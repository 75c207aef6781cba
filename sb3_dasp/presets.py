"""
The authors' per-dataset settings of RORL and DASP, by dataset name.

The numbers are the configuration of the code the paper's tables were trained with (the RORL code base with the
DASP terms on top): defaults per environment, then per-dataset values, and separate settings for the perturbed
(OOS / attack) benchmarks. Where the authors' DASP runs depart from RORL's own configuration, a RORL preset takes
RORL's value and a DASP preset the DASP one.

Names are ``"<env>-<level>"`` (``"hopper-medium-replay"``) and ``"<env>-medium-oos"`` for the perturbed settings::

    from sb3_dasp.presets import default_dataset, preset

    kwargs = preset("hopper-medium", "dasp")  # every per-dataset setting, explicit (see dasp_alpha below)
    dataset = default_dataset("hopper-medium")  # "mujoco/hopper/medium-v0"

The paper's alpha and sigma (:data:`PAPER_ALPHA`, :data:`PAPER_SIGMA`, :data:`PAPER_OOS_ALPHA`,
:data:`PAPER_OOS_SIGMA`): the paper's sigma equals the smoothing radii (``policy_smooth_eps`` = ``q_smooth_eps``)
of the medium datasets in the authors' code, so ``preset(name, sigma=...)`` sets both; in the perturbed settings
(the ``-oos`` presets) it equals the policy smoothing radius only (the Q radius is smaller on halfcheetah and
walker2d), so there it sets ``policy_smooth_eps`` alone. The paper's alpha is its
printed actor weight, while the code that made the tables used lambda = 10 (:data:`AUTHORS_DASP_LAMBDA`) on its
own density score, a different scale. The weight of the actor term belongs to the DASP model's score, so a DASP
preset leaves it to the model, ``dasp_alpha=None`` (:data:`sb3_dasp.dasp.dasp.DASP_ALPHAS`: the authors' lambda for
their model, ``policy_kwargs=dict(dasp_model="authors")``, and for the paper's model with the latent forward model,
1 for the default residual one), and sets 0 where the authors
turn the term off; the critic term keeps their lambda. ``preset(name, alpha=...)`` sets ``dasp_alpha`` to a number,
such as the paper's.
"""

import re
from typing import Any

from sb3_dasp.common.ensemble import DEFAULT_N_CRITICS
from sb3_dasp.common.validation import check_choice, check_number

#: Weight of both DASP terms in the authors' code, on every dataset: the actor's density penalty
#: (``dasp_alpha``) and the critic's (``dasp_critic_lambda``, inside Q smoothing).
AUTHORS_DASP_LAMBDA = 10.0

#: The paper's printed actor weight alpha per environment, standard benchmarks (see the module's note).
PAPER_ALPHA = {"halfcheetah": 0.1, "hopper": 0.1, "walker2d": 0.05}
#: The paper's printed state-noise scale sigma per environment, standard benchmarks (see the module's note).
PAPER_SIGMA = {"halfcheetah": 0.001, "hopper": 0.005, "walker2d": 0.01}
#: The paper's alpha on the perturbed (OOS / attack) benchmarks.
PAPER_OOS_ALPHA = {"halfcheetah": 0.1, "hopper": 0.1, "walker2d": 0.1}
#: The paper's sigma on the perturbed (OOS / attack) benchmarks.
PAPER_OOS_SIGMA = {"halfcheetah": 0.05, "hopper": 0.005, "walker2d": 0.07}

_OOS_SUFFIX = "-oos"

_RORL_KEYS = (
    "num_samples",
    "policy_smooth_eps",
    "policy_smooth_reg",
    "q_smooth_eps",
    "q_smooth_reg",
    "q_smooth_tau",
    "q_ood_eps",
    "q_ood_reg",
    "q_ood_uncertainty_reg",
    "q_ood_uncertainty_reg_min",
    "q_ood_uncertainty_decay",
    "n_critics",
)
#: The algorithms with presets.
PRESET_ALGOS = ("rorl", "dasp")


def _row(
    num_samples: int, smooth_eps: float, q_ood_reg: float, beta: tuple[float, float, float], n_critics: int
) -> dict[str, Any]:
    """
    One row of the per-dataset table.

    :param num_samples: perturbations per state (K)
    :param smooth_eps: radius of both the policy and the Q smoothing
    :param q_ood_reg: weight of the OOD-action penalty
    :param beta: uncertainty weight of that penalty: start, minimum, decay per gradient step
    :param n_critics: ensemble size
    :return: the row's constructor arguments
    """
    return {
        "num_samples": num_samples,
        "policy_smooth_eps": smooth_eps,
        "q_smooth_eps": smooth_eps,
        "q_ood_reg": q_ood_reg,
        "q_ood_uncertainty_reg": beta[0],
        "q_ood_uncertainty_reg_min": beta[1],
        "q_ood_uncertainty_decay": beta[2],
        "n_critics": n_critics,
    }


def _oos_row(
    num_samples: int,
    policy: tuple[float, float],
    q: tuple[float, float, float],
    q_ood: tuple[float, float],
    beta: tuple[float, float, float],
) -> dict[str, Any]:
    """
    One row of the perturbed-settings table (complete: these take no environment defaults).

    :param num_samples: perturbations per state (K)
    :param policy: policy smoothing radius and weight
    :param q: Q smoothing radius, weight and expectile
    :param q_ood: OOD-action penalty radius and weight
    :param beta: uncertainty weight of that penalty: start, minimum, decay per gradient step
    :return: the row's constructor arguments
    """
    return {
        "num_samples": num_samples,
        "policy_smooth_eps": policy[0],
        "policy_smooth_reg": policy[1],
        "q_smooth_eps": q[0],
        "q_smooth_reg": q[1],
        "q_smooth_tau": q[2],
        "q_ood_eps": q_ood[0],
        "q_ood_reg": q_ood[1],
        "q_ood_uncertainty_reg": beta[0],
        "q_ood_uncertainty_reg_min": beta[1],
        "q_ood_uncertainty_decay": beta[2],
        # the perturbed settings name no ensemble size: the authors' default of 10
        "n_critics": DEFAULT_N_CRITICS,
    }


# The environment defaults of the keys the per-dataset table has no column for (its columns repeat the others).
_ENV_DEFAULTS: dict[str, dict[str, Any]] = {
    "halfcheetah": {"policy_smooth_reg": 0.1, "q_smooth_reg": 0.0001, "q_smooth_tau": 0.2, "q_ood_eps": 0.0},
    "hopper": {"policy_smooth_reg": 0.1, "q_smooth_reg": 0.0001, "q_smooth_tau": 0.2, "q_ood_eps": 0.01},
    "walker2d": {"policy_smooth_reg": 1.0, "q_smooth_reg": 0.0001, "q_smooth_tau": 0.2, "q_ood_eps": 0.01},
}

# The DASP values; the RORL values where they differ are in _RORL_VALUES.
_DATASETS: dict[str, dict[str, Any]] = {
    "halfcheetah-random": _row(20, 0.001, 0.0, (0.0, 0.0, 0.0), 10),
    "halfcheetah-medium": _row(10, 0.001, 0.0, (0.0, 0.0, 0.0), 10),
    "halfcheetah-medium-expert": _row(10, 0.001, 0.0, (0.0, 0.0, 0.0), 10),
    "halfcheetah-medium-replay": _row(10, 0.001, 0.0, (0.0, 0.0, 0.0), 10),
    "halfcheetah-expert": _row(10, 0.005, 0.0, (0.0, 0.0, 0.0), 10),
    "hopper-random": _row(20, 0.005, 0.5, (1.0, 0.5, 1e-6), 10),
    "hopper-medium": _row(20, 0.005, 0.5, (2.0, 0.1, 1e-6), 10),
    "hopper-medium-expert": _row(20, 0.005, 0.5, (3.0, 1.0, 1e-6), 10),
    "hopper-medium-replay": _row(20, 0.005, 0.5, (0.1, 0.0, 1e-6), 10),
    "hopper-expert": _row(20, 0.005, 0.5, (4.0, 1.0, 1e-6), 10),
    "walker2d-random": _row(20, 0.005, 0.5, (5.0, 0.5, 1e-5), 10),
    "walker2d-medium": _row(20, 0.01, 0.1, (1.0, 0.1, 5e-7), 7),
    "walker2d-medium-expert": _row(20, 0.01, 0.1, (0.1, 0.1, 0.0), 10),
    "walker2d-medium-replay": _row(20, 0.01, 0.1, (0.1, 0.1, 0.0), 7),
    "walker2d-expert": _row(20, 0.005, 0.5, (1.0, 0.5, 1e-6), 10),
    "halfcheetah-medium-oos": _oos_row(20, (0.05, 1.0), (0.03, 0.0001, 0.2), (0.0, 0.0), (0.0, 0.0, 0.0)),
    "hopper-medium-oos": _oos_row(20, (0.005, 0.1), (0.005, 0.0001, 0.2), (0.02, 0.5), (2.0, 0.1, 1e-6)),
    "walker2d-medium-oos": _oos_row(20, (0.07, 0.5), (0.03, 0.0001, 0.2), (0.03, 0.5), (1.0, 0.1, 1e-6)),
}

# RORL's own configuration where the authors' DASP runs changed it.
_RORL_VALUES: dict[str, dict[str, Any]] = {
    "walker2d-medium": {
        "q_ood_uncertainty_reg": 0.1,
        "q_ood_uncertainty_reg_min": 0.1,
        "q_ood_uncertainty_decay": 0.0,
        "n_critics": 10,
    },
    "walker2d-medium-replay": {"n_critics": 10},
    "walker2d-expert": {"q_ood_uncertainty_reg_min": 0.7},
    "hopper-medium-oos": {"policy_smooth_reg": 0.01, "q_smooth_eps": 0.01, "q_ood_eps": 0.03},
}

# The authors' code turns the DASP actor term off by the environment id walker2d-medium-v2, which the standard and
# the perturbed runs both train on.
_DASP_ACTOR_OFF = ("walker2d-medium", "walker2d-medium-oos")

#: Every preset: the 15 standard datasets, then the 3 perturbed settings.
PRESET_NAMES: tuple[str, ...] = tuple(_DATASETS)


def preset(name: str, algo: str = "dasp", *, alpha: float | None = None, sigma: float | None = None) -> dict[str, Any]:
    """
    The constructor arguments of an algorithm for one dataset, every one explicit but DASP's ``dasp_alpha``, None
    where the authors' code turns the actor term on: the weight of the DASP model the policy holds (see the module's
    note).

    :param name: preset name, one of :data:`PRESET_NAMES`
    :param algo: ``"rorl"`` or ``"dasp"`` (any case)
    :param alpha: the paper's alpha: sets ``dasp_alpha`` (DASP only)
    :param sigma: the paper's sigma: sets both ``policy_smooth_eps`` and ``q_smooth_eps``, or, on an ``-oos``
        preset, ``policy_smooth_eps`` alone (the radius the paper's perturbed-benchmark sigma is)
    :return: a new dict of keyword arguments for the algorithm's constructor
    :raises ValueError: for an unknown name or algorithm, or ``alpha`` with RORL
    """
    check_choice("preset", name, PRESET_NAMES)
    if not isinstance(algo, str):
        raise ValueError(f"algo={algo!r} must be a name, one of {', '.join(PRESET_ALGOS)}")
    algo = algo.lower()
    check_choice("algo", algo, PRESET_ALGOS)
    for alias, value in (("alpha", alpha), ("sigma", sigma)):  # checked under the names passed
        if value is not None:
            check_number(alias, value, 0.0)
    env = name.split("-")[0]
    # the perturbed rows are complete; the standard ones fill in the environment defaults
    values = dict(_DATASETS[name]) if name.endswith(_OOS_SUFFIX) else {**_ENV_DEFAULTS[env], **_DATASETS[name]}
    if algo == "rorl":
        values.update(_RORL_VALUES.get(name, {}))
    kwargs = {key: values[key] for key in _RORL_KEYS}
    # RORL's published commands train every MuJoCo dataset with --norm_input: actor and critics see states
    # normalised by the dataset's mean and std, and the radii above are in units of that std (the DASP README's
    # command passes no --norm_input: benchmarks/RESULTS.md, Fidelity, stop 32)
    kwargs["normalize_observations"] = True
    if algo == "dasp":
        kwargs["dasp_alpha"] = 0.0 if name in _DASP_ACTOR_OFF else None  # None: the DASP model's weight
        kwargs["dasp_critic_lambda"] = AUTHORS_DASP_LAMBDA
    if alpha is not None:
        if algo != "dasp":
            raise ValueError(f"alpha sets dasp_alpha, which algorithm {algo!r} does not take; use algo='dasp'.")
        kwargs["dasp_alpha"] = alpha
    if sigma is not None:
        kwargs["policy_smooth_eps"] = sigma
        if not name.endswith(_OOS_SUFFIX):
            kwargs["q_smooth_eps"] = sigma
    return kwargs


def default_dataset(name: str) -> str:
    """
    The Minari dataset a preset trains on.

    Minari's remote holds the medium and expert levels (``mujoco/<env>/<level>-v0``); the other levels are built
    offline by ``python -m sb3_dasp.datasets`` (``local/<env>/<level>-v0``). The perturbed settings train on the
    medium dataset.

    :param name: preset name, one of :data:`PRESET_NAMES`
    :return: the Minari dataset id
    :raises ValueError: for an unknown name
    """
    check_choice("preset", name, PRESET_NAMES)
    env, level = name.removesuffix(_OOS_SUFFIX).split("-", 1)
    namespace = "mujoco" if level in ("medium", "expert") else "local"
    return f"{namespace}/{env}/{level}-v0"


def other_dataset(name: str, dataset_id: str) -> bool:
    """
    Whether a dataset id names another of the presets' datasets than the one a preset's settings are for: its
    ``<namespace>/<env>/<level>-v<N>`` form names a standard preset's environment and level, and they are not those
    of :func:`default_dataset` (any namespace and version). Ids of other forms (a subset, a mix, another task)
    are not judged: False.

    :param name: preset name, one of :data:`PRESET_NAMES`
    :param dataset_id: a Minari dataset id
    :return: True when the id names another preset's dataset
    :raises ValueError: for an unknown preset name
    """

    def named(dataset: str) -> str | None:
        parsed = env_and_level(dataset)
        return None if parsed is None else "-".join(parsed)

    standard = named(dataset_id) in PRESET_NAMES and not str(named(dataset_id)).endswith(_OOS_SUFFIX)
    return standard and named(dataset_id) != named(default_dataset(name))


def env_and_level(dataset_id: str) -> tuple[str, str] | None:
    """
    The environment and level a dataset id of the form ``<namespace>/<env>/<level>-v<N>`` names.

    :param dataset_id: a Minari dataset id
    :return: ``(env, level)``, e.g. ``("hopper", "medium")``; None for an id of another form
    """
    match = re.fullmatch(r"[^/]+/([^/]+)/([^/]+)-v\d+", dataset_id)
    return None if match is None else (match[1], match[2])


def apply_preset(hyperparams: dict[str, Any], algo: str = "dasp") -> dict[str, Any]:
    """
    Expand the ``preset`` key of a zoo configuration into the preset's constructor arguments.

    :param hyperparams: hyperparameters, optionally with ``"preset"``: a preset name
    :param algo: ``"rorl"`` or ``"dasp"``
    :return: a new dict: the preset's values, then every other key of ``hyperparams`` (explicit keys win),
        without ``preset``; a plain copy when there is no ``preset`` key
    """
    rest = dict(hyperparams)
    if "preset" not in rest:
        return rest
    return {**preset(rest.pop("preset"), algo), **rest}
