"""Benchmark runner: a grid of Minari datasets x configurations x seeds, trained offline at a gradient budget.

    python -m benchmarks.run --preset standard --namespace local --budget 10000 --seeds 0 1 2 --workers 2
    python -m benchmarks.run --datasets local/hopper/medium-v0 --configs dasp rorl sacn td3bc --oos --ray auto

Configurations: ``sacn``, ``edac``, ``rorl`` and ``dasp`` (the package's algorithms; RORL and DASP with the authors'
preset of the dataset, ``sb3_dasp.presets``, picked from the dataset id's environment and level), ``rorl-oos`` and
``dasp-oos`` (the perturbed-benchmark presets), then optional suffixes in this order: ``-a<alpha>`` (DASP's actor
weight ``dasp_alpha``), ``-k<K>`` (``num_samples``, the perturbations per state), ``-res`` (the DASP model's
residual forward model): ``dasp-a10-k4-res``; and ``td3bc`` (d3rlpy's TD3+BC, the ``anchors`` extra). A dataset
whose level has no preset (the expert/random mixes, the medium subsets) takes its environment's medium preset.
Every model is scored the same way: SB3's
``evaluate_policy`` on the dataset's environment, normalised with the dataset's reference scores, every
``--eval-freq`` gradient steps; the table reports the last evaluation, the best one (picked online, which an offline
method may not do) only in its own column. ``--oos`` also evaluates the final model on OOS-MuJoCo, both modes.

A cell (dataset x config x seed) writes ``<out>/cells/<dataset>/<config>/seed<k>/result.json`` atomically when
it ends (with the models and ``evaluations.npz`` beside it); a cell with that file is skipped, so a run resumes where
it stopped. Cells run in ``--workers`` spawned processes (one torch thread each), or as tasks of a Ray cluster with
``--ray ADDRESS`` (``local`` starts one here; the ``ray`` extra): its nodes need the repository and the datasets
at the same paths. At the end, from every cell of the grid: ``evaluations.csv`` (every evaluation), ``oos.csv``,
``results.md`` (tables, with the command and the machine) and PNG plots (the ``plots`` extra).
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing
import os
import platform
import re
import shlex
import sys
import time
from collections import defaultdict
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
import torch as th
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from benchmarks.presets import PRESETS, make_preset
from sb3_dasp import DASP, EDAC, RORL, SACN
from sb3_dasp.common.offline_sac import OfflineSAC
from sb3_dasp.datasets import resolve_dataset
from sb3_dasp.evaluation import NormalizedEvalCallback, evaluate_normalized
from sb3_dasp.oos import OOS_LEVELS, OOS_MODES, evaluate_oos
from sb3_dasp.presets import PRESET_NAMES, preset

#: The algorithm of each configuration's first word.
ALGORITHMS: dict[str, type[OfflineSAC]] = {"sacn": SACN, "edac": EDAC, "rorl": RORL, "dasp": DASP}
#: A configuration name of an SB3 algorithm (see the module docstring).
CONFIG_PATTERN = re.compile(
    r"(?P<algo>sacn|edac|rorl|dasp)(?P<oos>-oos)?(?:-a(?P<alpha>\d+(?:\.\d*)?(?:e-?\d+)?))?(?:-k(?P<k>\d+))?(?P<res>-res)?"
)

#: Name of the file that marks a finished cell.
RESULT_FILE = "result.json"

#: Settings that may differ between the invocations of one grid.
FREE_SETTINGS = ("out_dir", "datasets_path")

#: Columns of an evaluation in ``evaluations.csv`` (and keys of a cell result's ``evaluations``).
EVAL_KEYS = ("step", "mean_return", "std_return", "normalized_score", "normalized_score_std")


@dataclass(frozen=True)
class Settings:
    """
    What every cell of a run shares.

    :param out_dir: Output folder of the run.
    :param budget: Gradient steps per cell.
    :param eval_freq: Gradient steps between evaluations (divides ``budget``).
    :param eval_episodes: Episodes per evaluation.
    :param n_critics: Critics of every SB3 algorithm (None: the configuration's own, 10 or the preset's).
    :param pretrain_steps: DASP model pretraining steps (not counted in ``budget``).
    :param batch_size: Minibatch size of every algorithm.
    :param precision: ``precision`` of DASP and SAC-N.
    :param oos: Evaluate the final model on OOS-MuJoCo (three levels, both modes).
    :param oos_episodes: Episodes per OOS condition.
    :param oos_start_step: Agent steps before the OOS perturbation (the paper: 500; an episode that ends earlier is
        never perturbed).
    :param datasets_path: ``MINARI_DATASETS_PATH`` of the workers.
    """

    out_dir: str
    budget: int
    eval_freq: int
    eval_episodes: int = 10
    n_critics: int | None = None
    pretrain_steps: int = 100_000
    batch_size: int = 256
    precision: str = "fp32"
    oos: bool = False
    oos_episodes: int = 10
    oos_start_step: int = 500
    datasets_path: str = ""


def preset_name(dataset_id: str, oos: bool = False) -> str:
    """
    The preset of a dataset: ``<env>-<level>`` from an id ``<namespace>/<env>/<level>-v<k>``, the environment's
    medium preset for levels without one, and the ``-oos`` preset with ``oos``.

    :param dataset_id: Minari dataset id.
    :param oos: The perturbed-benchmark preset.
    :return: A name of :data:`sb3_dasp.presets.PRESET_NAMES`.
    """
    parts = dataset_id.split("/")
    if len(parts) < 2:
        raise ValueError(f"Dataset id {dataset_id!r} names no environment: use <namespace>/<env>/<level>-v<k>")
    env, level = parts[-2], re.sub(r"-v\d+$", "", parts[-1])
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
            "(dasp), -k<K> (rorl, dasp) and -res (dasp) suffixes, or td3bc"
        )
    algo = match["algo"]
    uses_preset = algo in ("rorl", "dasp")
    if not uses_preset and (match["oos"] or match["k"]):
        raise ValueError(f"Configuration {config!r}: -oos and -k<K> need rorl or dasp")
    if algo != "dasp" and (match["alpha"] or match["res"]):
        raise ValueError(f"Configuration {config!r}: -a<alpha> and -res need dasp")
    kwargs: dict[str, Any] = preset(preset_name(dataset_id, bool(match["oos"])), algo) if uses_preset else {}
    if match["alpha"]:
        kwargs["dasp_alpha"] = float(match["alpha"])
    if match["k"]:
        kwargs["num_samples"] = int(match["k"])
    if match["res"]:
        kwargs["policy_kwargs"] = {"dasp_forward_model": "residual"}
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


def cell_dir(settings: Settings, dataset_id: str, config: str, seed: int) -> Path:
    """
    Folder of one cell.

    :param settings: Run settings.
    :param dataset_id: Minari dataset id.
    :param config: Configuration name.
    :param seed: Seed.
    :return: ``<out>/cells/<dataset id with / as __>/<config>/seed<seed>``.
    """
    return Path(settings.out_dir) / "cells" / dataset_id.replace("/", "__") / config / f"seed{seed}"


def _eval_env(dataset: minari.MinariDataset, seed: int) -> DummyVecEnv:
    env = DummyVecEnv([lambda: Monitor(gym.make(dataset.env_spec))])
    env.seed(seed)
    return env


def run_cell(dataset_id: str, config: str, seed: int, settings: Settings) -> dict[str, Any]:
    """
    Train and evaluate one cell (in a worker: one torch thread).

    :param dataset_id: Minari dataset id (stored locally).
    :param config: Configuration name.
    :param seed: Seed of training and of the evaluation episodes.
    :param settings: Run settings.
    :return: The cell's result: settings, ``evaluations`` (step, returns, normalised scores), ``train_seconds``,
        ``steps_per_second`` and, with ``settings.oos``, the rows of ``evaluate_oos``.
    """
    th.set_num_threads(1)
    if settings.datasets_path:
        os.environ["MINARI_DATASETS_PATH"] = settings.datasets_path
    folder = cell_dir(settings, dataset_id, config, seed)
    folder.mkdir(parents=True, exist_ok=True)
    dataset = resolve_dataset(dataset_id, download=False)
    env_id = dataset.env_spec.id
    evaluations: list[dict[str, float]] = []
    eval_seed = 10_000 + seed
    algorithm = config_algorithm(config, dataset_id)
    kwargs = None if algorithm is None else algorithm[1]
    start = time.time()
    if algorithm is None:
        from benchmarks.anchors import train_td3bc

        eval_env = _eval_env(dataset, eval_seed)

        def on_eval(policy: Any, step: int) -> None:
            result = evaluate_normalized(policy, eval_env, dataset, settings.eval_episodes)
            evaluations.append(
                {
                    "step": step,
                    "mean_return": result["mean_return"],
                    "std_return": result["std_return"],
                    "normalized_score": result["mean_normalized_score"],
                    "normalized_score_std": result["std_normalized_score"],
                }
            )

        model: Any = train_td3bc(
            dataset, settings.budget, settings.eval_freq, on_eval, seed, settings.batch_size, folder / "last_model.d3"
        )
    else:
        algo, kwargs = algorithm
        if settings.n_critics is not None:
            kwargs["n_critics"] = settings.n_critics
        if algo is DASP:
            kwargs["dasp_pretrain_steps"] = settings.pretrain_steps
        model = algo(
            "MlpPolicy",
            dataset=dataset,
            batch_size=settings.batch_size,
            precision=settings.precision,
            download=False,
            seed=seed,
            **kwargs,
        )
        callback = NormalizedEvalCallback(
            _eval_env(dataset, eval_seed),
            dataset=dataset,
            eval_freq=settings.eval_freq,
            n_eval_episodes=settings.eval_episodes,
            log_path=str(folder),
            best_model_save_path=str(folder),
            verbose=0,
        )
        model.learn(settings.budget, callback=callback)
        for step, returns, scores in zip(
            callback.evaluations_timesteps,
            callback.evaluations_results,
            callback.evaluations_normalized,
            strict=True,
        ):
            evaluations.append(
                {
                    "step": int(step),
                    "mean_return": float(np.mean(returns)),
                    "std_return": float(np.std(returns)),
                    "normalized_score": float(np.mean(scores)),
                    "normalized_score_std": float(np.std(scores)),
                }
            )
    train_seconds = time.time() - start
    result: dict[str, Any] = {
        "dataset": dataset_id,
        "config": config,
        "seed": seed,
        "env_id": env_id,
        "config_kwargs": kwargs,
        "settings": asdict(settings),
        "evaluations": evaluations,
        "train_seconds": train_seconds,
        "steps_per_second": settings.budget / train_seconds,
    }
    if settings.oos:
        result["oos"] = evaluate_oos(
            model,
            env_id,
            n_eval_episodes=settings.oos_episodes,
            dataset=dataset,
            seed=eval_seed,
            start_step=settings.oos_start_step,
        )
    return result


def write_result(settings: Settings, result: dict[str, Any]) -> Path:
    """
    Write a cell's result file atomically (temporary file, then rename), marking the cell finished.

    :param settings: Run settings.
    :param result: The cell's result (``run_cell``).
    :return: Path of the result file.
    """
    path = cell_dir(settings, result["dataset"], result["config"], result["seed"]) / RESULT_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1))
    os.replace(tmp, path)
    return path


def _worker_init() -> None:
    th.set_num_threads(1)


def run_grid(
    cells: Sequence[tuple[str, str, int]],
    settings: Settings,
    workers: int = 1,
    ray_address: str | None = None,
) -> list[tuple[str, str, int]]:
    """
    Run the cells not finished yet and write each result as it comes.

    :param cells: ``(dataset_id, config, seed)`` of the grid.
    :param settings: Run settings.
    :param workers: Number of local processes (1: in this process); ignored with ``ray_address``.
    :param ray_address: Address of a Ray cluster (``"local"``: start one here), or None.
    :return: The cells that ran (the others were finished already).
    """
    load_results(settings, cells)
    todo = [cell for cell in cells if not (cell_dir(settings, *cell) / RESULT_FILE).exists()]
    print(f"{len(cells) - len(todo)} of {len(cells)} cells finished already, {len(todo)} to run", flush=True)

    def done(result: dict[str, Any]) -> None:
        last = result["evaluations"][-1]["normalized_score"] if result["evaluations"] else float("nan")
        print(
            f"done {result['dataset']} {result['config']} seed {result['seed']}: last score {last:.1f}, "
            f"{result['steps_per_second']:.1f} steps/s -> {write_result(settings, result)}",
            flush=True,
        )

    if not todo:
        return todo
    if ray_address is not None:
        import ray

        repo = str(Path(__file__).resolve().parent.parent)
        env_vars = {"PYTHONPATH": repo, "MINARI_DATASETS_PATH": settings.datasets_path}
        if ray_address == "local":
            ray.init(include_dashboard=False, runtime_env={"env_vars": env_vars})
        else:
            ray.init(address=ray_address, runtime_env={"env_vars": env_vars})
        try:
            remote = ray.remote(num_cpus=1)(run_cell)
            pending = [remote.remote(*cell, settings) for cell in todo]
            while pending:
                finished, pending = ray.wait(pending)
                done(ray.get(finished[0]))
        finally:
            ray.shutdown()
    elif workers <= 1:
        for cell in todo:
            done(run_cell(*cell, settings))
    else:
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init) as pool:
            futures = [pool.submit(run_cell, *cell, settings) for cell in todo]
            for future in as_completed(futures):
                done(future.result())
    return todo


def load_results(settings: Settings, cells: Iterable[tuple[str, str, int]]) -> list[dict[str, Any]]:
    """
    The results of the finished cells among ``cells``, checked to have been run with ``settings``.

    :param settings: Run settings.
    :param cells: ``(dataset_id, config, seed)`` of the grid.
    :return: Their results, in grid order.
    """
    paths = [cell_dir(settings, *cell) / RESULT_FILE for cell in cells]
    results = [json.loads(path.read_text()) for path in paths if path.exists()]
    expected = {key: value for key, value in asdict(settings).items() if key not in FREE_SETTINGS}
    # a setting added after a cell ran had its default then
    defaults = {item.name: item.default for item in fields(Settings)}
    for result in results:
        found = {key: result["settings"].get(key, defaults[key]) for key in expected}
        if found != expected:
            changed = {key: (found[key], value) for key, value in expected.items() if found[key] != value}
            raise ValueError(
                f"Cell {result['dataset']} {result['config']} seed {result['seed']} of {settings.out_dir} was run "
                f"with other settings (found, now): {changed}; use another --out."
            )
    return results


def write_csvs(results: Sequence[dict[str, Any]], out_dir: Path) -> None:
    """
    Write ``evaluations.csv`` (one row per evaluation) and, for cells with OOS rows, ``oos.csv``.

    :param results: Cell results.
    :param out_dir: Output folder.
    """
    with open(out_dir / "evaluations.csv", "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["dataset", "config", "seed", *EVAL_KEYS])
        for result in results:
            for row in result["evaluations"]:
                writer.writerow([result["dataset"], result["config"], result["seed"], *(row[k] for k in EVAL_KEYS)])
    oos = [result for result in results if "oos" in result]
    if oos:
        write_oos_csv(oos, out_dir / "oos.csv")


def write_oos_csv(results: Sequence[dict[str, Any]], path: Path) -> None:
    """
    Write the OOS rows of cell results as a CSV, one row per cell and condition.

    :param results: Cell results with ``oos`` rows.
    :param path: The CSV file.
    """
    keys = ["mode", "level", "score", "score_std", "decrease", "perturbed_fraction", "mean_episode_length"]
    with open(path, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["dataset", "config", "seed", *keys])
        for result in results:
            for row in result["oos"]:
                writer.writerow([result["dataset"], result["config"], result["seed"], *(row[k] for k in keys)])


def mean_std(values: Sequence[float], digits: int = 1) -> str:
    """``mean ± std`` of ``values`` with ``digits`` decimals, or ``-`` when there are none."""
    return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}" if values else "-"


def refuse_overwrite(*paths: Path, overwrite: bool = False) -> None:
    """Stop before any work when a report would replace an earlier run's: results files keep what a run printed.

    :param paths: the files the command is about to write
    :param overwrite: replace them anyway (the command's ``--overwrite``)
    :raises SystemExit: naming the files that exist, unless ``overwrite``
    """
    existing = [str(path) for path in paths if path.exists()]
    if existing and not overwrite:
        raise SystemExit(f"Refusing to overwrite {', '.join(existing)}: pass --overwrite, or write elsewhere")


def finished_cells(out: Path) -> list[tuple[Path, dict[str, Any]]]:
    """
    The finished cells under a grid's ``--out`` folder, whatever grid wrote them.

    :param out: The grid's ``--out`` folder.
    :return: ``(cell folder, result)`` of each finished cell, sorted by folder.
    :raises SystemExit: when there is none.
    """
    paths = sorted(out.glob(f"cells/*/*/seed*/{RESULT_FILE}"))
    if not paths:
        raise SystemExit(f"No finished cells under {out}/cells: run benchmarks/run.py with --out {out} first")
    return [(path.parent, json.loads(path.read_text())) for path in paths]


def _groups(results: Sequence[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for result in results:
        groups[result["dataset"], result["config"]].append(result)
    return groups


def markdown_tables(results: Sequence[dict[str, Any]]) -> str:
    """
    The scores table (last normalised score, mean ± std over seeds; the best evaluation in its own column) and,
    for cells with OOS rows, the OOS table (:func:`oos_table`).

    :param results: Cell results.
    :return: Markdown.
    """
    lines = [
        "| Dataset | Config | Seeds | Last score | Best score (online pick) | Steps/s |",
        "|---|---|---|---|---|---|",
    ]
    for (dataset, config), group in _groups(results).items():
        last = [r["evaluations"][-1]["normalized_score"] for r in group]
        best = [max(e["normalized_score"] for e in r["evaluations"]) for r in group]
        speed = np.mean([r["steps_per_second"] for r in group])
        lines.append(f"| {dataset} | {config} | {len(group)} | {mean_std(last)} | {mean_std(best)} | {speed:.1f} |")
    oos = oos_table(results)
    return "\n".join(lines) + "\n" + (f"\n{oos}" if oos else "")


def oos_table(results: Sequence[dict[str, Any]]) -> str:
    """
    The OOS table of the cells with OOS rows: clean score, then the decrease in % per mode and level, over the
    seeds whose episodes reached the perturbation.

    :param results: Cell results (those without ``oos`` rows are left out).
    :return: Markdown, empty without OOS rows.
    """
    conditions = [(mode, level) for mode in OOS_MODES for level in OOS_LEVELS]
    groups = {key: [r for r in group if "oos" in r] for key, group in _groups(results).items()}
    if not any(groups.values()):
        return ""
    header = " | ".join(f"{mode} {level}" for mode, level in conditions)
    lines = [
        "OOS-MuJoCo: decrease of the score in % (mean ± std over the seeds whose episodes reached the "
        "perturbation, their number in brackets; - where none did; perturbed: share of the episodes still "
        "running at the perturbation, perturbed conditions pooled).",
        "",
        f"| Dataset | Config | Seeds | Clean score | {header} | Perturbed |",
        "|---|---|---|---|" + "---|" * len(conditions) + "---|",
    ]
    for (dataset, config), group in groups.items():
        if not group:
            continue
        clean = [r["oos"][0]["score"] for r in group]
        cells = []
        for mode, level in conditions:
            rows = [row for r in group for row in r["oos"] if row["mode"] == mode and row["level"] == level]
            decreases = [row["decrease"] for row in rows if row["perturbed_fraction"] > 0]
            cells.append(f"{mean_std(decreases)} ({len(decreases)})" if decreases else "-")
        perturbed = np.mean([row["perturbed_fraction"] for r in group for row in r["oos"][1:]])
        lines.append(
            f"| {dataset} | {config} | {len(group)} | {mean_std(clean)} | {' | '.join(cells)} | {perturbed:.2f} |"
        )
    return "\n".join(lines) + "\n"


def write_plots(results: Sequence[dict[str, Any]], out_dir: Path) -> list[Path]:
    """
    Learning curves per dataset (mean ± std of the normalised score over seeds) and a bar chart of the last scores.

    :param results: Cell results.
    :param out_dir: Output folder.
    :return: The PNG files written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = _groups(results)
    datasets = list(dict.fromkeys(dataset for dataset, _ in groups))
    configs = list(dict.fromkeys(config for _, config in groups))
    paths = []
    for dataset in datasets:
        fig, ax = plt.subplots(figsize=(6, 4))
        for config in configs:
            group = groups.get((dataset, config))
            if not group:
                continue
            steps = [e["step"] for e in group[0]["evaluations"]]
            scores = np.array([[e["normalized_score"] for e in r["evaluations"]] for r in group])
            mean, std = scores.mean(axis=0), scores.std(axis=0)
            ax.plot(steps, mean, label=f"{config} ({len(group)} seeds)")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ax.set(xlabel="gradient steps", ylabel="normalised score", title=dataset)
        ax.legend()
        fig.tight_layout()
        paths.append(out_dir / f"curves_{dataset.replace('/', '__')}.png")
        fig.savefig(paths[-1], dpi=100)
        plt.close(fig)
    fig, ax = plt.subplots(figsize=(max(6, 1.5 * len(datasets) * len(configs) / 2), 4))
    width = 0.8 / len(configs)
    for i, config in enumerate(configs):
        last = [[r["evaluations"][-1]["normalized_score"] for r in groups.get((d, config), [])] for d in datasets]
        means = [np.mean(values) if values else np.nan for values in last]
        stds = [np.std(values) if values else np.nan for values in last]
        ax.bar(np.arange(len(datasets)) + i * width, means, width, yerr=stds, capsize=3, label=config)
    ax.set_xticks(np.arange(len(datasets)) + 0.4 - width / 2, [d.split("/")[-1] for d in datasets], rotation=20)
    ax.set(ylabel="last normalised score", title="Last normalised score (mean ± std over seeds)")
    ax.legend()
    fig.tight_layout()
    paths.append(out_dir / "bars_last_score.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    return paths


def machine_description() -> str:
    """
    One line on the machine: CPU, cores, load, Python, torch and whether the CPU has AMX.

    :return: The line.
    """
    cpu = platform.processor() or platform.machine()
    if Path("/proc/cpuinfo").exists():
        info = Path("/proc/cpuinfo").read_text()
        names = re.findall(r"model name\s*:\s*(.*)", info)
        cpu = names[0] if names else cpu
        cpu += ", AMX" if "amx_bf16" in info else ", no AMX"
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    return (
        f"{cpu}, {os.cpu_count()} cores (load {load}), Python {platform.python_version()}, torch {th.__version__}, "
        f"no GPU used"
    )


def write_report(
    results: Sequence[dict[str, Any]], settings: Settings, out_dir: Path, command: str, n_cells: int
) -> str:
    """
    Write ``evaluations.csv``, ``oos.csv``, the plots and ``results.md`` (command, settings, machine, tables).

    :param results: Results of the finished cells.
    :param settings: Run settings.
    :param out_dir: Output folder.
    :param command: The command line of the run.
    :param n_cells: Number of cells of the grid.
    :return: The markdown of ``results.md``.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    write_csvs(results, out_dir)
    plots = write_plots(results, out_dir) if results else []
    files = ["evaluations.csv", *(["oos.csv"] if settings.oos else []), *(path.name for path in plots)]
    text = "\n".join(
        [
            f"# Results ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})",
            "",
            f"Command: `{command}`",
            "",
            f"Budget {settings.budget} gradient steps per cell, evaluation every {settings.eval_freq} steps over "
            f"{settings.eval_episodes} episodes; critics: {settings.n_critics or 'each configuration its own'}, "
            f"DASP pretraining "
            f"{settings.pretrain_steps} steps, batch {settings.batch_size}, precision {settings.precision}"
            + (
                f"; OOS {settings.oos_episodes} episodes per condition, perturbation after "
                f"{settings.oos_start_step} agent steps"
                if settings.oos
                else ""
            )
            + f". {len(results)} of {n_cells} cells finished.",
            "",
            f"Machine: {machine_description()}",
            "",
            "Normalised scores on the D4RL scale with the datasets' reference scores. Last = the final evaluation "
            "(what the tables report); best = the best evaluation, picked online.",
            "",
            markdown_tables(results) if results else "No finished cell.\n",
            "Files: " + ", ".join(files),
            "",
        ]
    )
    (out_dir / "results.md").write_text(text)
    return text


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """
    Parse the command line.

    :param argv: Arguments (None: ``sys.argv[1:]``).
    :return: The arguments.
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=PRESETS, help="an experiment of the paper (datasets, configs, --oos)")
    parser.add_argument("--namespace", default="local", help="Minari namespace of the preset's datasets")
    parser.add_argument("--size", type=int, default=1_000_000, help="size the recipe built (names the subsets)")
    parser.add_argument("--datasets", nargs="+", help="Minari dataset ids (override the preset's)")
    parser.add_argument("--configs", nargs="+", help="configurations (default: the preset's, or dasp rorl sacn td3bc)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--budget", type=int, default=10_000, help="gradient steps per cell")
    parser.add_argument("--eval-freq", type=int, default=1_000, help="gradient steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--n-critics", type=int, help="critics of every SB3 configuration (default: their own)")
    parser.add_argument("--pretrain-steps", type=int, default=100_000, help="DASP model pretraining steps")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--precision", choices=["fp32", "bf16", "auto"], default="fp32")
    parser.add_argument("--oos", action="store_true", help="evaluate the final models on OOS-MuJoCo")
    parser.add_argument("--oos-episodes", type=int, default=10)
    parser.add_argument("--oos-start-step", type=int, default=500, help="agent steps before the perturbation")
    parser.add_argument("--workers", type=int, default=2, help="local worker processes")
    parser.add_argument("--ray", metavar="ADDRESS", help="run the cells on a Ray cluster ('local': start one)")
    parser.add_argument("--report-only", action="store_true", help="only write the outputs of the finished cells")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "run"))
    args = parser.parse_args(argv)
    preset = make_preset(args.preset, args.namespace, args.size) if args.preset else None
    args.datasets = args.datasets or (preset.datasets if preset else None)
    if not args.datasets:
        parser.error("give --preset or --datasets")
    args.configs = args.configs or (preset.configs if preset else ["dasp", "rorl", "sacn", "td3bc"])
    args.oos = args.oos or bool(preset and preset.oos)
    for config, dataset in ((config, dataset) for config in args.configs for dataset in args.datasets):
        try:  # check the names before any cell runs
            config_algorithm(config, dataset)
        except ValueError as error:
            parser.error(str(error))
    if args.budget % args.eval_freq:
        parser.error(f"--eval-freq {args.eval_freq} must divide --budget {args.budget} (the last evaluation)")
    return args


def main(argv: Sequence[str] | None = None) -> str:
    """
    Run the grid, then write the CSVs, plots and ``results.md`` of its finished cells.

    :param argv: Arguments (None: ``sys.argv[1:]``).
    :return: The markdown of ``results.md``.
    """
    args = parse_args(argv)
    settings = Settings(
        out_dir=args.out,
        budget=args.budget,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        n_critics=args.n_critics,
        pretrain_steps=args.pretrain_steps,
        batch_size=args.batch_size,
        precision=args.precision,
        oos=args.oos,
        oos_episodes=args.oos_episodes,
        oos_start_step=args.oos_start_step,
        datasets_path=os.environ.get("MINARI_DATASETS_PATH", ""),
    )
    cells = [(dataset, config, seed) for dataset in args.datasets for config in args.configs for seed in args.seeds]
    if not args.report_only:
        run_grid(cells, settings, args.workers, args.ray)
    command = "python -m benchmarks.run " + shlex.join(sys.argv[1:] if argv is None else argv)
    text = write_report(load_results(settings, cells), settings, Path(args.out), command, len(cells))
    print(text)
    return text


if __name__ == "__main__":
    main()
