"""What the benchmark scripts share: configuration names, finished grid cells, report helpers (the machine line,
the command with every option spelled out) and a Hopper-sized random dataset written in a temporary
``MINARI_DATASETS_PATH``.

A configuration name (``benchmarks/run.py``'s ``--configs``, whose docstring says what each part means) is ``sacn``,
``edac``, ``rorl`` or ``dasp`` with the optional suffixes ``-oos``, ``-a<alpha>``, ``-k<K>``, ``-res``,
``-authors``, ``-norm``, ``-raw`` and ``-ainit`` in this order (:data:`CONFIG_PATTERN`), or ``td3bc``; a finished
cell of a grid is a folder ``<out>/cells/<dataset>/<config>/seed<k>`` holding :data:`RESULT_FILE`. A name fixes what the
package's defaults may change: ``dasp`` is the paper's DASP model with its latent forward model (``-res``: the
residual one) at the authors' lambda (``-a<alpha>``: another weight), so the package's default DASP is
``dasp-a1-res``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import re
import shlex
import subprocess
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
import torch as th

from sb3_dasp import ALGORITHMS
from sb3_dasp.common.offline_sac import OfflineSAC
from sb3_dasp.common.saving import read_saved_data, saved_zip_path
from sb3_dasp.presets import AUTHORS_DASP_LAMBDA, PRESET_ALGOS, PRESET_NAMES, env_and_level, preset

#: Observation and action sizes of Hopper-v5, those of :func:`hopper_sized_dataset`.
OBS_DIM, ACT_DIM = 11, 3

#: A configuration name of an SB3 algorithm (see the module docstring).
CONFIG_PATTERN = re.compile(
    rf"(?P<algo>{'|'.join(ALGORITHMS)})(?P<oos>-oos)?(?:-a(?P<alpha>\d+(?:\.\d*)?(?:e-?\d+)?))?(?:-k(?P<k>\d+))?(?P<res>-res)?"
    r"(?P<authors>-authors)?(?P<norm>-norm)?(?P<raw>-raw)?(?P<init>-ainit)?"
)

#: Name of the file that marks a finished cell.
RESULT_FILE = "result.json"
#: A cell's evaluation seed is this plus its training seed (its evaluations add their step; OOS runs from it).
EVAL_SEED_OFFSET = 10_000


def preset_name(dataset_id: str, oos: bool = False) -> str:
    """
    The preset of a dataset: ``<env>-<level>`` from an id ``<namespace>/<env>/<level>-v<k>``, the environment's
    medium preset for levels without one, and the ``-oos`` preset with ``oos``.

    :param dataset_id: Minari dataset id.
    :param oos: The perturbed-benchmark preset.
    :return: A name of :data:`sb3_dasp.presets.PRESET_NAMES`.
    """
    parsed = env_and_level(dataset_id)
    if parsed is None:
        raise ValueError(f"Dataset id {dataset_id!r} names no environment: use <namespace>/<env>/<level>-v<k>")
    env, level = parsed
    name = f"{env}-medium-oos" if oos else f"{env}-{level}"
    if name not in PRESET_NAMES and not oos:
        name = f"{env}-medium"
    if name not in PRESET_NAMES:
        raise ValueError(f"No preset for dataset {dataset_id!r} (environment {env!r}): known {PRESET_NAMES}")
    return name


def config_algorithm(config: str, dataset_id: str) -> tuple[type[OfflineSAC], dict[str, Any]] | None:
    """
    The algorithm and constructor arguments of a configuration on a dataset, or None for the ``td3bc`` anchor.

    :param config: Configuration name (see the module docstring).
    :param dataset_id: Minari dataset id (its environment and level pick the preset).
    :return: The algorithm class and its arguments.
    """
    if config == "td3bc":
        return None
    match = CONFIG_PATTERN.fullmatch(config)
    if match is None:
        raise ValueError(
            f"Unknown configuration {config!r}: sacn, edac, rorl[-oos] or dasp[-oos] with optional -a<alpha> "
            "(dasp), -k<K> (rorl, dasp), -res or -authors (dasp), -norm (sacn, edac), -raw (rorl, dasp) and -ainit "
            "suffixes, or td3bc"
        )
    algo = match["algo"]
    uses_preset = algo in PRESET_ALGOS
    if not uses_preset and (match["oos"] or match["k"] or match["raw"]):
        raise ValueError(f"Configuration {config!r}: -oos, -k<K> and -raw need rorl or dasp")
    if algo != "dasp" and (match["alpha"] or match["res"] or match["authors"]):
        raise ValueError(f"Configuration {config!r}: -a<alpha>, -res and -authors need dasp")
    if match["res"] and match["authors"]:
        raise ValueError(
            f"Configuration {config!r}: -res is a forward model of the paper's DASP model, not the authors'"
        )
    if uses_preset and match["norm"]:
        raise ValueError(f"Configuration {config!r}: the presets of rorl and dasp normalise states already")
    kwargs: dict[str, Any] = preset(preset_name(dataset_id, bool(match["oos"])), algo) if uses_preset else {}
    if match["alpha"]:
        kwargs["dasp_alpha"] = float(match["alpha"])
    elif kwargs.get("dasp_alpha", 0.0) is None:  # a name means the authors' lambda whatever the DASP model
        kwargs["dasp_alpha"] = AUTHORS_DASP_LAMBDA
    if match["k"]:
        kwargs["num_samples"] = int(match["k"])
    if match["norm"] or match["raw"]:  # -raw: raw states, radii in raw units, as the authors' DASP command line
        kwargs["normalize_observations"] = bool(match["norm"])
    policy_kwargs: dict[str, Any] = {}
    if algo == "dasp" and not match["authors"]:  # the paper's model, latent unless -res whatever the default
        policy_kwargs["dasp_forward_model"] = "residual" if match["res"] else "latent"
    if match["authors"]:  # as their code trains it: on raw states, which its weight of 10 was set for
        policy_kwargs.update(dasp_model="authors", dasp_normalize_states=False)
    if match["init"]:
        policy_kwargs["weight_init"] = "authors"
    if policy_kwargs:
        kwargs["policy_kwargs"] = policy_kwargs
    return ALGORITHMS[algo], kwargs


def load_cell_model(folder: Path, config: str) -> OfflineSAC:
    """
    The final model of a cell of an SB3 configuration, on the CPU.

    :param folder: The cell's folder.
    :param config: Its configuration name.
    :return: The model of ``last_model.zip``.
    """
    match = CONFIG_PATTERN.fullmatch(config)
    if match is None:
        raise ValueError(f"Configuration {config!r} has no SB3 model")
    return ALGORITHMS[match["algo"]].load(folder / "last_model.zip", device="cpu")


def finished_cells(out: Path, must_exist: bool = True) -> list[tuple[Path, dict[str, Any]]]:
    """
    The finished cells under a grid's ``--out`` folder, whatever grid wrote them.

    :param out: The grid's ``--out`` folder.
    :param must_exist: Refuse a folder without any (False: an empty list).
    :return: ``(cell folder, result)`` of each finished cell, sorted by folder.
    :raises SystemExit: when there is none and ``must_exist``.
    """
    paths = sorted(out.glob(f"cells/*/*/seed*/{RESULT_FILE}"))
    if not paths and must_exist:
        raise SystemExit(f"No finished cells under {out}/cells: run benchmarks/run.py with --out {out} first")
    return [(path.parent, json.loads(path.read_text())) for path in paths]


def other_training_data(model_path: str | Path, dataset_id: str) -> str | None:
    """Why a model zip cannot be measured on ``dataset_id`` (it was trained on another dataset), or None.

    :param model_path: the model zip
    :param dataset_id: the dataset the measurement would use
    :return: a message naming both datasets, or None when the zip's ``dataset_id`` is ``dataset_id`` (or unknown)
    """
    trained_on = read_saved_data(saved_zip_path(model_path)).get("dataset_id")
    if trained_on is None or trained_on == dataset_id:
        return None
    return f"{model_path} was trained on {trained_on}, not --dataset {dataset_id}: pass --dataset {trained_on}"


def mean_std(values: Sequence[float], digits: int = 1) -> str:
    """``mean ± std`` of ``values`` with ``digits`` decimals (the population std, ddof 0), the value alone when
    there is one (no spread to show), or ``-`` when there are none."""
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}" if len(values) else "-"


def score_at_step(folder: Path, step: int) -> float:
    """The normalised score (mean over episodes) of a cell's evaluation at ``step``, from its ``evaluations.npz``.

    :param folder: The cell's folder.
    :param step: The step of its model (``num_timesteps`` of ``last_model.zip``).
    :return: The score of that evaluation, the model's own.
    :raises SystemExit: when the cell has no evaluation at ``step`` (its file and its model are of other steps: a
        stop between the evaluation and the model's save, or a cell being extended).
    """
    evaluations = np.load(folder / "evaluations.npz")
    rows = np.flatnonzero(evaluations["timesteps"] == step)
    if not len(rows):
        raise SystemExit(
            f"{folder}: its model is at step {step} and its evaluations.npz has no row at that step "
            f"(rows at {evaluations['timesteps'].tolist()}): resume the cell to its next evaluation, then analyse it"
        )
    return float(evaluations["normalized_results"][rows[-1]].mean())


def model_step(folder: Path) -> int:
    """The step of a cell's ``last_model.zip`` (its ``num_timesteps``), read without loading the model."""
    return int(read_saved_data(folder / "last_model.zip")["num_timesteps"])


def code_commit() -> str | None:
    """The git commit of the code this process runs (its checkout's ``HEAD``, with ``-dirty`` when ``sb3_dasp`` or
    the benchmark scripts differ from it), or None outside a git checkout (or without git)."""
    root = Path(__file__).resolve().parents[1]
    git = ["git", "-C", str(root)]
    try:
        head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        changed = subprocess.run([*git, "diff", "--quiet", "HEAD", "--", "sb3_dasp", "benchmarks/*.py"], check=False)
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("-dirty" if changed.returncode else "")


def trained_precision(result: dict[str, Any]) -> str:
    """The precision a finished cell trained in: recorded in its result since stop 31; for earlier cells its
    setting, which is ``auto`` (resolved on the machine that trained it, not recorded) unless it named one."""
    return result.get("resolved_precision") or result["settings"]["precision"]


def refuse_overwrite(*paths: Path, overwrite: bool = False) -> None:
    """Stop before any work when a report would replace an earlier run's: results files keep what a run printed.

    :param paths: the files the command is about to write
    :param overwrite: replace them anyway (the command's ``--overwrite``)
    :raises SystemExit: naming the files that exist, unless ``overwrite``
    """
    existing = [str(path) for path in paths if path.exists()]
    if existing and not overwrite:
        raise SystemExit(f"Refusing to overwrite {', '.join(existing)}: pass --overwrite, or write elsewhere")


def machine_description(device: str = "cpu") -> str:
    """
    One line on the machine: CPU, cores (and those this process may use), AMX, load, Python and torch, and the GPU
    when the work ran on one.

    :param device: The device the work ran on (``"cpu"`` or ``"cuda"``).
    :return: The line.
    """
    cpu = platform.processor() or platform.machine()
    if Path("/proc/cpuinfo").exists():
        info = Path("/proc/cpuinfo").read_text()
        names = re.findall(r"model name\s*:\s*(.*)", info)
        cpu = names[0] if names else cpu
        cpu += ", AMX" if "amx_bf16" in info else ", no AMX"
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    return (
        f"{cpu}, {os.cpu_count()} cores ({usable} usable, load {load}), Python {platform.python_version()}, "
        f"torch {th.__version__}, " + (f"GPU {th.cuda.get_device_name()}" if device == "cuda" else "no GPU used")
    )


def spelled_out_command(module: str, args: argparse.Namespace, skip: Sequence[str] = ()) -> str:
    """The command that reruns a script with every option spelled out, defaults included.

    :param module: the script's module (``python -m MODULE``)
    :param args: its parsed command line (``--flag`` for True, left out when None or False, lists spread)
    :param skip: options left out (their ``args`` names)
    :return: the command, quoted for a shell
    """
    parts = ["python", "-m", module]
    for key, value in vars(args).items():
        if key in skip or value is None or value is False:
            continue
        parts.append(f"--{key.replace('_', '-')}")
        if value is not True:
            parts.extend(map(str, value) if isinstance(value, list) else [str(value)])
    return shlex.join(parts)


@contextlib.contextmanager
def minari_datasets_path(path: str | Path) -> Iterator[None]:
    """Set ``MINARI_DATASETS_PATH`` to ``path`` inside the block, and back to what it was (or unset) after it.

    :param path: the folder Minari reads and writes datasets in
    """
    saved = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = saved


def hopper_sized_dataset(n_transitions: int, seed: int = 0, episode_length: int = 1000) -> minari.MinariDataset:
    """A Minari dataset of random Hopper-sized transitions in episodes of ``episode_length`` steps (no env
    stepping), written with Minari's own writer into ``$MINARI_DATASETS_PATH``.

    :param n_transitions: number of transitions (rounded down to whole episodes)
    :param seed: seed of the random transitions
    :param episode_length: steps per episode
    :return: the dataset
    """
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(n_transitions // episode_length):
        episodes.append(
            EpisodeBuffer(
                id=i,
                observations=rng.standard_normal((episode_length + 1, OBS_DIM)),
                actions=rng.uniform(-1, 1, (episode_length, ACT_DIM)).astype(np.float32),
                rewards=rng.standard_normal(episode_length),
                terminations=np.zeros(episode_length, dtype=bool),
                truncations=np.r_[np.zeros(episode_length - 1, dtype=bool), True],
            )
        )
    return minari.create_dataset_from_buffers(
        "bench/hopper/random-v0", episodes, env=gym.make("Hopper-v5").spec, algorithm_name="random"
    )
