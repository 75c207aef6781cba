"""Benchmark runner: a grid of Minari datasets x configurations x seeds, trained offline at a gradient budget.

    python -m benchmarks.run --preset standard --namespace local --budget 10000 --seeds 0 1 2 --workers 2
    python -m benchmarks.run --datasets local/hopper/medium-v0 --configs dasp-a1-res rorl sacn td3bc --oos --ray local

Configurations: ``sacn``, ``edac``, ``rorl`` and ``dasp`` (the package's algorithms; RORL and DASP with the authors'
preset of the dataset, ``sb3_dasp.presets``, picked from the dataset id's environment and level), ``rorl-oos`` and
``dasp-oos`` (the perturbed-benchmark presets; ``dasp`` is the paper's DASP model with its latent forward model at
the authors' lambda of 10, whatever the package's defaults), then optional suffixes in this order: ``-a<alpha>``
(DASP's actor weight ``dasp_alpha``), ``-k<K>`` (``num_samples``, the perturbations per state), ``-res`` (the DASP
model's residual forward model; the package's default DASP is ``dasp-a1-res``), ``-authors`` (the DASP model of the
authors' code as they train it, ``dasp_model="authors"`` on raw states, jointly from the first step:
``--pretrain-steps`` is the paper's model's), ``-norm`` (SAC-N and EDAC on normalised states, as RORL's presets and
its SAC-10 and EDAC commands), ``-raw`` (RORL and DASP with the preset's ``normalize_observations`` off: raw
states, radii in raw units, as the authors' DASP command passes no ``--norm_input``), ``-ainit`` (the authors'
initialisation, ``weight_init="authors"``):
``dasp-a10-k4-res-ainit``; and ``td3bc`` (d3rlpy's TD3+BC, the ``anchors`` extra). A dataset whose level has no
preset (the expert/random mixes, the medium subsets) takes its environment's medium preset. Every model is scored
the same way: SB3's ``evaluate_policy`` on the dataset's environment, normalised with the dataset's reference
scores, every ``--eval-freq`` gradient steps; the table reports the last evaluation, the best one (picked online,
which an offline method may not do) only in its own column. ``--oos`` also evaluates the final model on OOS-MuJoCo,
both modes.

A cell (dataset x config x seed) writes ``<out>/cells/<dataset>/<config>/seed<k>/result.json`` atomically when it
ends (with the models and ``evaluations.npz`` beside it); a cell with that file is skipped, so a run resumes where
it stopped, and a cell of an SB3 configuration stopped mid-way goes on from its last evaluation's model, ending as
it would have if never stopped (``cell_settings.json`` holds the settings it started with; other ones, or none, are
refused). Each evaluation's episodes are seeded by its step (``10000 + seed + step``; TD3+BC's env is seeded once, at
``10000 + seed``). ``--extend`` takes cells finished at a smaller
``--budget`` on to the new one the same way, as if the run had had the larger budget from the start. Cells run in
``--workers`` spawned processes (``--threads`` torch threads each, 1 by default), or as tasks of a Ray cluster with
``--ray ADDRESS`` (``local`` starts one here; the ``ray`` extra): its nodes need the repository and the datasets at
the same paths. At the end, from every cell of the grid: ``evaluations.csv`` (every evaluation), ``oos.csv``,
``results.md`` (tables, with the command and the machine, naming the folder's finished cells of other commands,
which it leaves out) and PNG plots (the ``plots`` extra). A run that finds every cell finished only prints the
tables, leaving the folder's files as they are (another command's report among them); ``--report-only`` rewrites
them for this command.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from benchmarks.common import config_algorithm, finished_cells
from benchmarks.grid import Settings, cell_dir, load_results, run_grid
from benchmarks.presets import DEFAULT_CONFIGS, PRESETS, make_preset
from benchmarks.report import markdown_tables, write_report
from sb3_dasp.common.precision import PRECISIONS
from sb3_dasp.dasp.dasp import DASP_SCHEDULES
from sb3_dasp.datasets import DatasetNotFoundError, resolve_dataset
from sb3_dasp.oos import DEFAULT_START_STEP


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
    parser.add_argument(
        "--configs", nargs="+", help=f"configurations (default: the preset's, or {' '.join(DEFAULT_CONFIGS)})"
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--budget", type=int, default=10_000, help="gradient steps per cell")
    parser.add_argument("--eval-freq", type=int, default=1_000, help="gradient steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--n-critics", type=int, help="critics of every SB3 configuration (default: their own)")
    parser.add_argument(
        "--pretrain-steps",
        type=int,
        default=DASP_SCHEDULES["paper"].pretrain_steps,
        help="paper's DASP model's pretraining",
    )
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--precision", choices=PRECISIONS, default="fp32")
    parser.add_argument("--oos", action="store_true", help="evaluate the final models on OOS-MuJoCo")
    parser.add_argument("--oos-episodes", type=int, default=10)
    parser.add_argument(
        "--oos-start-step", type=int, default=DEFAULT_START_STEP, help="agent steps before the perturbation"
    )
    parser.add_argument("--workers", type=int, default=2, help="local worker processes")
    parser.add_argument("--threads", type=int, default=1, help="PyTorch threads of each cell")
    parser.add_argument("--ray", metavar="ADDRESS", help="run the cells on a Ray cluster ('local': start one)")
    parser.add_argument("--report-only", action="store_true", help="only write the outputs of the finished cells")
    parser.add_argument(
        "--extend",
        action="store_true",
        help="take cells finished at a smaller --budget on to this one, from their last model (SB3 configurations)",
    )
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "run"))
    args = parser.parse_args(argv)
    preset = make_preset(args.preset, args.namespace, args.size) if args.preset else None
    args.datasets = args.datasets or (preset.datasets if preset else None)
    if not args.datasets:
        parser.error("give --preset or --datasets")
    args.configs = args.configs or (preset.configs if preset else list(DEFAULT_CONFIGS))
    args.oos = args.oos or bool(preset and preset.oos)
    for config, dataset in ((config, dataset) for config in args.configs for dataset in args.datasets):
        try:  # check the names before any cell runs
            config_algorithm(config, dataset)
        except ValueError as error:
            parser.error(str(error))
    if args.threads < 1 or args.workers < 1:
        parser.error(f"--threads {args.threads} and --workers {args.workers} must be at least 1")
    for name, values in (("--datasets", args.datasets), ("--configs", args.configs), ("--seeds", args.seeds)):
        repeated = sorted({str(value) for value in values if values.count(value) > 1})
        if repeated:  # a cell made twice would count twice in the tables (and two workers would share its folder)
            parser.error(f"{name} names {', '.join(repeated)} more than once: give each once")
    for name, value, least in (
        ("--budget", args.budget, 1),
        ("--eval-freq", args.eval_freq, 1),
        ("--eval-episodes", args.eval_episodes, 1),
        ("--pretrain-steps", args.pretrain_steps, 0),
        ("--batch-size", args.batch_size, 1),
        ("--oos-episodes", args.oos_episodes, 1),
        ("--oos-start-step", args.oos_start_step, 1),
    ):
        if value < least:  # refused here, not in every cell (or, for the OOS ones, after all the training)
            parser.error(f"{name} {value} must be at least {least}")
    if args.n_critics is not None and args.n_critics < 1:
        parser.error(f"--n-critics {args.n_critics} must be at least 1")
    if args.oos:
        for dataset in args.datasets:
            limit = _episode_limit(dataset)
            if limit is not None and args.oos_start_step >= limit:
                parser.error(
                    f"--oos-start-step {args.oos_start_step} is not below {dataset}'s episode limit of {limit} "
                    f"steps: no OOS episode would be perturbed; pass one below {limit} (the protocol's is "
                    f"{DEFAULT_START_STEP})"
                )
    if args.budget % args.eval_freq:
        parser.error(f"--eval-freq {args.eval_freq} must divide --budget {args.budget} (the last evaluation)")
    return args


def _episode_limit(dataset_id: str) -> int | None:
    """The episode limit of a locally stored dataset's environment (None when it has none or is not stored: the
    cells report a missing dataset)."""
    try:
        spec = resolve_dataset(dataset_id, download=False).env_spec
    except DatasetNotFoundError:
        return None
    return None if spec is None else spec.max_episode_steps


def main(argv: Sequence[str] | None = None) -> str:
    """
    Run the grid, then write the CSVs, plots and ``results.md`` of its finished cells (when a cell ran, or with
    ``--report-only``).

    :param argv: Arguments (None: ``sys.argv[1:]``).
    :return: The markdown of ``results.md``, or of the tables when nothing ran and nothing was written.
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
        threads=args.threads,
    )
    cells = [(dataset, config, seed) for dataset in args.datasets for config in args.configs for seed in args.seeds]
    if not args.report_only and not run_grid(cells, settings, args.workers, args.ray, args.extend):
        text = (
            f"Nothing ran: the files under {args.out} are left as they are (--report-only rewrites them for this "
            f"command).\n\n{markdown_tables(load_results(settings, cells))}"
        )
        print(text)
        return text
    command = "python -m benchmarks.run " + shlex.join(sys.argv[1:] if argv is None else argv)
    folders = {cell_dir(settings, *cell) for cell in cells}
    others = [
        f"{result['dataset']} {result['config']} seed{result['seed']}"
        for folder, result in finished_cells(Path(args.out), must_exist=False)
        if folder not in folders
    ]
    text = write_report(load_results(settings, cells), settings, Path(args.out), command, len(cells), others)
    print(text)
    return text


if __name__ == "__main__":
    main()
