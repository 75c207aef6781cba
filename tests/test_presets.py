"""The presets against the authors' tables (parsed from the markdown notes), the YAML files, and the helpers."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
import yaml

from sb3_dasp.dasp.dasp import DASP_ALPHAS
from sb3_dasp.presets import (
    PAPER_ALPHA,
    PAPER_OOS_ALPHA,
    PAPER_OOS_SIGMA,
    PAPER_SIGMA,
    PRESET_ALGOS,
    PRESET_NAMES,
    apply_preset,
    default_dataset,
    env_and_level,
    other_dataset,
    preset,
)

REPO = Path(__file__).resolve().parents[1]
AUTHORS_MD = Path(__file__).resolve().parents[2] / "shared/paper/authors-training.md"
ENVS = ("halfcheetah", "hopper", "walker2d")

RORL_KEYS = {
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
}
DASP_KEYS = RORL_KEYS | {"dasp_alpha", "dasp_critic_lambda"}
INT_KEYS = {"num_samples", "n_critics"}
BETA_KEYS = ("q_ood_uncertainty_reg", "q_ood_uncertainty_reg_min", "q_ood_uncertainty_decay")

# The constructor arguments each row or column label of the tables stands for; a label of several keys has one
# value per key (" / "-separated), or one value for all of them.
LABEL_KEYS: dict[str, tuple[str, ...]] = {
    "num_samples": ("num_samples",),
    "policy_smooth_eps / q_smooth_eps": ("policy_smooth_eps", "q_smooth_eps"),
    "policy_smooth_reg": ("policy_smooth_reg",),
    "q_smooth_reg": ("q_smooth_reg",),
    "q_smooth_tau": ("q_smooth_tau",),
    "q_ood_eps": ("q_ood_eps",),
    "q_ood_reg": ("q_ood_reg",),
    "q_ood_uncertainty_reg / _min / _decay": BETA_KEYS,
    "smooth eps (policy = Q)": ("policy_smooth_eps", "q_smooth_eps"),
    "beta start / min / decay per step": BETA_KEYS,
    "num_qs": ("n_critics",),
    "policy eps / reg": ("policy_smooth_eps", "policy_smooth_reg"),
    "Q eps / reg / tau": ("q_smooth_eps", "q_smooth_reg", "q_smooth_tau"),
    "q_ood eps / reg": ("q_ood_eps", "q_ood_reg"),
    "beta start / min / decay": BETA_KEYS,
}

# RORL's values named in a dataset label's note, "(DASP; RORL: ...)", transcribed by hand: the note's text, and
# what it sets.
RORL_LABEL_NOTES: dict[str, tuple[str, dict[str, Any]]] = {
    "walker2d-medium": (
        "RORL: 0.1 / 0.1 / 0, 10 critics",
        {"q_ood_uncertainty_reg": 0.1, "q_ood_uncertainty_reg_min": 0.1, "q_ood_uncertainty_decay": 0, "n_critics": 10},
    ),
    "walker2d-medium-replay": ("RORL: 10 critics", {"n_critics": 10}),
}
# The perturbed table names no ensemble size: the authors' runs use 10 critics ("Networks: ... 10 critics").
OOS_N_CRITICS = 10


def _tables(text: str) -> list[list[list[str]]]:
    """
    The markdown tables of a text, each as its rows of cells (header first, separator row dropped).

    :param text: markdown text
    :return: the tables in order
    """
    tables: list[list[list[str]]] = []
    current: list[list[str]] = []
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
            if not all(set(cell) <= {"-", " "} for cell in cells):
                current.append(cells)
        elif current:
            tables.append(current)
            current = []
    return tables


def _cell(label: str, cell: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """
    The values of one cell, as the DASP runs and RORL's configuration set them.

    :param label: the cell's row or column label (a key of ``LABEL_KEYS``)
    :param cell: its text: values separated by " / ", each a number, "(per dataset)" (no value), or
        "X (RORL Y)" (DASP X, RORL Y)
    :return: ``(dasp_values, rorl_values)``
    """
    keys = LABEL_KEYS[label]
    parts = cell.split(" / ")
    if len(parts) == 1:
        parts = parts * len(keys)
    assert len(parts) == len(keys), (label, cell)
    dasp: dict[str, Any] = {}
    rorl: dict[str, Any] = {}
    for key, part in zip(keys, parts, strict=True):
        if part == "(per dataset)":
            continue
        match = re.fullmatch(r"(\S+) \(RORL (\S+)\)", part)
        dasp_text, rorl_text = match.groups() if match else (part, part)
        dasp[key], rorl[key] = float(dasp_text), float(rorl_text)
    return dasp, rorl


def _dataset_label(label: str) -> tuple[list[str], str]:
    """
    The datasets a row label names, and its note in parentheses.

    :param label: e.g. "halfcheetah-medium, -medium-expert" or "walker2d-medium (DASP; RORL: 10 critics)"
    :return: the full dataset names, and the note ("" when none)
    """
    names, _, note = label.partition(" (")
    first, *more = names.split(", ")
    env = first.split("-")[0]
    return [first, *(env + suffix for suffix in more)], note.removesuffix(")")


def _expected(text: str) -> dict[tuple[str, str], dict[str, Any]]:
    """
    Every preset's RORL keys for both algorithms, built from the markdown's tables.

    :param text: the authors' settings (markdown)
    :return: ``{(preset name, algo): values}``
    """
    env_table, dataset_table, oos_table = (table for table in _tables(text) if table[0][0] in ("key", "dataset"))
    env_columns = [column.removesuffix(" default") for column in env_table[0][1:]]
    assert env_columns == list(ENVS)
    defaults: dict[str, dict[str, Any]] = {env: {} for env in ENVS}
    for label, *cells in env_table[1:]:
        for env, cell in zip(env_columns, cells, strict=True):
            dasp, rorl = _cell(label, cell)
            assert dasp == rorl, "the environment defaults mark no difference"
            defaults[env].update(dasp)

    expected: dict[tuple[str, str], dict[str, Any]] = {}
    notes: dict[str, str] = {}
    for label, *cells in dataset_table[1:]:
        names, note = _dataset_label(label)
        for name in names:
            if note:
                notes[name] = note
            env = name.split("-")[0]
            dasp, rorl = dict(defaults[env]), dict(defaults[env])
            for column, cell in zip(dataset_table[0][1:], cells, strict=True):
                dasp_cell, rorl_cell = _cell(column, cell)
                dasp.update(dasp_cell)
                rorl.update(rorl_cell)
            if name in RORL_LABEL_NOTES:
                note_text, rorl_values = RORL_LABEL_NOTES[name]
                assert note_text in note, (name, note)
                rorl.update(rorl_values)
            expected[name, "dasp"], expected[name, "rorl"] = dasp, rorl
    assert set(notes) == set(RORL_LABEL_NOTES), "every RORL note in a label is transcribed"

    for label, *cells in oos_table[1:]:
        (name,), _ = _dataset_label(label)
        dasp, rorl = {"n_critics": OOS_N_CRITICS}, {"n_critics": OOS_N_CRITICS}
        for column, cell in zip(oos_table[0][1:], cells, strict=True):
            dasp_cell, rorl_cell = _cell(column, cell)
            dasp.update(dasp_cell)
            rorl.update(rorl_cell)
        expected[f"{name}-oos", "dasp"], expected[f"{name}-oos", "rorl"] = dasp, rorl
    return expected


@pytest.fixture(scope="module")
def authors_text() -> str:
    """The authors' settings (markdown), from the shared folder next to the repository."""
    if not AUTHORS_MD.exists():
        pytest.skip(f"the authors' settings ({AUTHORS_MD}) are not checked out next to the repository")
    return AUTHORS_MD.read_text()


@pytest.fixture(scope="module")
def expected(authors_text) -> dict[tuple[str, str], dict[str, Any]]:
    """The presets' values parsed from the authors' tables."""
    return _expected(authors_text)


def test_every_value_matches_the_authors_tables(expected):
    assert sorted(name for name, _ in expected) == sorted(name for name in PRESET_NAMES for _ in ("rorl", "dasp"))
    for (name, algo), values in expected.items():
        kwargs = preset(name, algo)
        assert {key: kwargs[key] for key in RORL_KEYS} == values, (name, algo)


def test_dasp_weights_match_the_authors_code(authors_text):
    weight = float(re.search(r"dasp_lambda = (\d+)", authors_text).group(1))
    # "the actor term is on for every dataset **except walker2d-medium**", which the perturbed runs train on too
    actor_off = re.search(r"actor term is on for every dataset\s+\*\*except\s+(\S+)\*\*", authors_text).group(1)
    for name in PRESET_NAMES:
        kwargs = preset(name, "dasp")
        off = name.removesuffix("-oos") == actor_off
        # on: the DASP model's own weight, which is the authors' lambda for their model
        assert kwargs["dasp_alpha"] == (0.0 if off else None), name
        assert kwargs["dasp_critic_lambda"] == weight, name
    assert DASP_ALPHAS["authors"] == weight


@pytest.mark.parametrize("algo", ["rorl", "dasp"])
def test_presets_are_fully_explicit_and_fresh(algo):
    keys = (RORL_KEYS if algo == "rorl" else DASP_KEYS) | {"normalize_observations"}
    assert len(PRESET_NAMES) == 18
    for name in PRESET_NAMES:
        kwargs = preset(name, algo)
        assert set(kwargs) == keys, name
        # RORL's published commands (its README) pass --norm_input for every MuJoCo run, attack runs included
        assert kwargs.pop("normalize_observations") is True, name
        if kwargs.get("dasp_alpha", 0.0) is None:  # the DASP model's weight
            del kwargs["dasp_alpha"]
        assert all(type(kwargs[key]) is (int if key in INT_KEYS else float) for key in kwargs), kwargs
        kwargs["num_samples"] = -1
        assert preset(name, algo)["num_samples"] > 0
    assert preset("hopper-medium", algo.upper()) == preset("hopper-medium", algo)


def test_paper_alpha_and_sigma_aliases():
    assert set(PAPER_ALPHA) == set(PAPER_SIGMA) == set(PAPER_OOS_ALPHA) == set(PAPER_OOS_SIGMA) == set(ENVS)
    for env in ENVS:
        medium, oos = preset(f"{env}-medium"), preset(f"{env}-medium-oos")
        assert PAPER_SIGMA[env] == medium["policy_smooth_eps"] == medium["q_smooth_eps"]
        # in the perturbed settings the paper's sigma is the policy smoothing radius
        assert PAPER_OOS_SIGMA[env] == oos["policy_smooth_eps"]
    kwargs = preset("hopper-medium", alpha=0.1, sigma=0.02)
    assert kwargs["dasp_alpha"] == 0.1
    assert kwargs["policy_smooth_eps"] == kwargs["q_smooth_eps"] == 0.02
    assert preset("hopper-medium", "rorl", sigma=0.02)["q_smooth_eps"] == 0.02
    # on the perturbed presets the paper's sigma is the policy radius alone: the authors' Q radius stays
    for algo in PRESET_ALGOS:
        oos = preset("halfcheetah-medium-oos", algo, sigma=PAPER_OOS_SIGMA["halfcheetah"])
        assert oos == preset("halfcheetah-medium-oos", algo) and oos["q_smooth_eps"] == 0.03
        assert preset("walker2d-medium-oos", algo, sigma=0.1)["policy_smooth_eps"] == 0.1
        assert preset("walker2d-medium-oos", algo, sigma=0.1)["q_smooth_eps"] == 0.03
    assert preset("walker2d-medium", alpha=PAPER_ALPHA["walker2d"])["dasp_alpha"] == 0.05


def test_unknown_names_and_algorithms_are_refused():
    unknown = r"preset='hopper-meduim' is not one of .*'walker2d-medium-oos'\. Did you mean 'hopper-medium'\?"
    with pytest.raises(ValueError, match=unknown):
        preset("hopper-meduim")
    with pytest.raises(ValueError, match=r"algo='sacn' is not one of 'rorl', 'dasp'\."):
        preset("hopper-medium", "sacn")
    with pytest.raises(ValueError, match=r"'rorl'"):
        preset("hopper-medium", "rorl", alpha=0.1)
    with pytest.raises(ValueError, match=r"algo=None must be a name, one of rorl, dasp"):
        preset("hopper-medium", None)
    with pytest.raises(ValueError, match=r"alpha=-0.1 must be a number >= 0.0"):  # under the alias passed
        preset("hopper-medium", alpha=-0.1)
    with pytest.raises(ValueError, match=r"sigma='0.01' must be a number >= 0.0"):
        preset("hopper-medium", sigma="0.01")
    with pytest.raises(ValueError, match=r"'ant-medium'"):
        default_dataset("ant-medium")
    for name in (5, None):  # no string: refused alike, not a TypeError of the name search
        with pytest.raises(ValueError, match=rf"preset={name!r} is not one of 'halfcheetah-random'"):
            preset(name)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match=rf"preset={name!r} is not one of"):
            default_dataset(name)  # type: ignore[arg-type]


def test_default_dataset():
    assert default_dataset("hopper-medium") == "mujoco/hopper/medium-v0"
    assert default_dataset("walker2d-expert") == "mujoco/walker2d/expert-v0"
    assert default_dataset("halfcheetah-medium-replay") == "local/halfcheetah/medium-replay-v0"
    assert default_dataset("hopper-medium-expert") == "local/hopper/medium-expert-v0"
    assert default_dataset("walker2d-random") == "local/walker2d/random-v0"
    assert default_dataset("walker2d-medium-oos") == "mujoco/walker2d/medium-v0"


def test_other_dataset():
    """True only for an id of another standard preset's dataset, whatever its namespace and version."""
    assert not other_dataset("hopper-medium", "mujoco/hopper/medium-v0")
    assert not other_dataset("hopper-medium", "local/hopper/medium-v2")
    assert not other_dataset("hopper-medium-oos", "mujoco/hopper/medium-v0")  # the perturbed settings' data
    assert other_dataset("hopper-medium-replay", "mujoco/hopper/medium-v0")
    assert other_dataset("walker2d-medium", "bench1m/hopper/medium-v0")
    assert other_dataset("hopper-medium", "mujoco/hopper/expert-v0")
    for unjudged in ("local/hopper/medium-200000-v0", "test/hopper/refs-v0", "hopper-medium", "x/hopper/medium-oos-v0"):
        assert not other_dataset("hopper-expert", unjudged)
    with pytest.raises(ValueError, match="preset='hopper-mediun' is not one of"):
        other_dataset("hopper-mediun", "mujoco/hopper/medium-v0")


def test_env_and_level_of_a_dataset_id():
    assert env_and_level("mujoco/hopper/medium-expert-v0") == ("hopper", "medium-expert")
    assert env_and_level("bench1m/walker2d/medium-200000-v12") == ("walker2d", "medium-200000")
    for other in ("hopper-medium-v0", "mujoco/hopper/medium", "a/b/hopper/medium-v0", "mujoco/hopper/medium-vx"):
        assert env_and_level(other) is None


def test_apply_preset():
    hyperparams = {"preset": "hopper-medium", "n_critics": 2, "n_timesteps": 10}
    expanded = apply_preset(hyperparams, "dasp")
    assert "preset" not in expanded
    assert expanded["n_critics"] == 2
    assert expanded["n_timesteps"] == 10
    assert expanded == {**preset("hopper-medium"), "n_critics": 2, "n_timesteps": 10}
    assert hyperparams["preset"] == "hopper-medium", "the input is left as it was"
    plain = {"n_critics": 2}
    assert apply_preset(plain, "rorl") == plain
    assert apply_preset(plain, "rorl") is not plain


@pytest.mark.parametrize(
    ("file", "algo", "suffix"), [("rorl", "rorl", ""), ("dasp", "dasp", ""), ("dasp_oos", "dasp", "-oos")]
)
def test_yaml_entries(file, algo, suffix):
    config = yaml.safe_load((REPO / "sb3_dasp" / "hyperparams" / f"{file}.yml").read_text())
    assert set(config) == {"Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"}
    allowed = (RORL_KEYS if algo == "rorl" else DASP_KEYS) | {"dataset", "n_timesteps", "policy"}
    allowed |= {"normalize_observations"}
    for env_id, entry in config.items():
        name = entry["preset"]
        assert name == f"{env_id.split('-')[0].lower()}-medium{suffix}"
        assert name in PRESET_NAMES
        assert entry["dataset"] == default_dataset(name)
        assert entry["n_timesteps"] == 3e6
        assert entry["policy"] == "MlpPolicy"
        assert set(entry) == {"preset", "dataset", "n_timesteps", "policy"}
        assert set(apply_preset(entry, algo)) <= allowed
