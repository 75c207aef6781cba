"""Command line of the dataset builders: ``python -m sb3_dasp.datasets <command> ...`` (``--help`` for each)."""

from __future__ import annotations

import argparse
import inspect
import logging
from collections.abc import Callable, Sequence
from typing import Any

import torch as th
from minari import MinariDataset

from sb3_dasp.datasets.behavior import export_policy, train_behavior
from sb3_dasp.datasets.publish import DatasetBusyError
from sb3_dasp.datasets.recipes import hopper_recipe
from sb3_dasp.datasets.rollout import collect
from sb3_dasp.datasets.transforms import combine, mix, replay, subset


def default(func: Callable[..., Any], name: str) -> Any:
    """The default of ``func``'s argument ``name``, so that each command's defaults are its function's.

    :param func: the function a command calls
    :param name: the argument
    :return: its default (a tuple as a list, as argparse gives a ``nargs`` option)
    """
    value = inspect.signature(func).parameters[name].default
    return list(value) if isinstance(value, tuple) else value


def make_parser() -> argparse.ArgumentParser:
    """
    Build the argument parser of the dataset commands.

    :return: The parser; each sub-command stores its function in ``func``.
    """
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--threads", type=int, default=1, help="PyTorch CPU threads (1 is fastest for small MLPs)")
    output = argparse.ArgumentParser(add_help=False, parents=[common])
    output.add_argument("--dataset-id", required=True, help="id of the new dataset, e.g. local/hopper/medium-v0")
    output.add_argument("--force", action="store_true", help="replace an existing dataset with this id")
    refs = argparse.ArgumentParser(add_help=False)
    refs.add_argument("--ref-min-score", type=float, help="random reference return (None: D4RL's if known)")
    refs.add_argument("--ref-max-score", type=float, help="expert reference return (None: D4RL's if known)")

    parser = argparse.ArgumentParser(prog="python -m sb3_dasp.datasets", description=__doc__)
    commands = parser.add_subparsers(required=True, metavar="command")
    shown = argparse.ArgumentDefaultsHelpFormatter  # each command's --help gives its defaults, its function's

    cmd = commands.add_parser(
        "train-behavior", formatter_class=shown, parents=[common], help="train SB3 SAC online, checkpointing"
    )
    cmd.add_argument("env_id", help="Gymnasium environment id, e.g. Hopper-v5")
    cmd.add_argument("--steps", type=int, default=default(train_behavior, "steps"), help="environment steps")
    cmd.add_argument("--every", type=int, default=default(train_behavior, "every"), help="steps between checkpoints")
    cmd.add_argument(
        "--out",
        default=default(train_behavior, "out_dir"),
        help="folder of the checkpoints and of <prefix>-returns.csv",
    )
    cmd.add_argument(
        "--seed", type=int, default=default(train_behavior, "seed"), help="seed of SAC and of the environments"
    )
    cmd.add_argument(
        "--learning-starts",
        type=int,
        default=default(train_behavior, "learning_starts"),
        help="random steps before learning",
    )
    cmd.add_argument(
        "--n-eval-episodes",
        type=int,
        default=default(train_behavior, "n_eval_episodes"),
        help="deterministic episodes per evaluation",
    )
    cmd.add_argument("--save-replay-buffer", action="store_true", help="also save the replay buffer at checkpoints")
    cmd.add_argument("--force", action="store_true", help="replace an earlier run of this environment in --out")
    cmd.set_defaults(
        func=lambda a: train_behavior(
            a.env_id,
            a.steps,
            a.every,
            a.out,
            a.seed,
            a.learning_starts,
            a.n_eval_episodes,
            a.save_replay_buffer,
            force=a.force,
        )
    )

    cmd = commands.add_parser(
        "export-policy", formatter_class=shown, parents=[common], help="save the actor of a SAC checkpoint alone"
    )
    cmd.add_argument("checkpoint", help="SB3 SAC model zip")
    cmd.add_argument("--out", required=True, help="actor file to write (.zip)")
    cmd.add_argument("--force", action="store_true", help="replace an existing --out file")
    cmd.set_defaults(func=lambda a: export_policy(a.checkpoint, a.out, a.force))

    cmd = commands.add_parser(
        "collect", formatter_class=shown, parents=[output, refs], help="roll out policies into a dataset"
    )
    cmd.add_argument("env_id", help="Gymnasium environment id, e.g. Hopper-v5")
    cmd.add_argument(
        "--policy",
        nargs="+",
        default=[default(collect, "policy")],
        help="'random', a shipped level ('medium'), SB3 SAC zips, this package's model zips or export-policy "
        "files (several: equal shares, in order)",
    )
    cmd.add_argument("--size", type=int, default=default(collect, "size"), help="number of transitions")
    cmd.add_argument("--n-envs", type=int, default=default(collect, "n_envs"), help="environments stepped together")
    cmd.add_argument(
        "--seed",
        type=int,
        default=default(collect, "seed"),
        help="seed of the environments (sub-environment i of the k-th policy: seed + k * n_envs + i) and the "
        "sampled actions; independent collections need seeds at least --n-envs times their number of policies apart",
    )
    cmd.add_argument("--deterministic", action="store_true", help="deterministic actions instead of sampled ones")
    cmd.add_argument(
        "--chunk-steps",
        type=int,
        default=default(collect, "chunk_steps"),
        help="transitions kept in memory between writes",
    )
    cmd.set_defaults(
        func=lambda a: collect(
            a.env_id,
            a.dataset_id,
            a.policy,
            a.size,
            a.n_envs,
            a.seed,
            a.deterministic,
            a.ref_min_score,
            a.ref_max_score,
            a.force,
            a.chunk_steps,
        )
    )

    cmd = commands.add_parser(
        "mix", formatter_class=shown, parents=[output], help="mix expert and random data with an exact ratio"
    )
    cmd.add_argument("--expert", required=True, help="id of the expert dataset")
    cmd.add_argument("--random", required=True, help="id of the random dataset")
    cmd.add_argument(
        "--random-ratio", type=float, default=default(mix, "random_ratio"), help="proportion of random transitions"
    )
    cmd.add_argument("--size", type=int, default=default(mix, "size"), help="number of transitions")
    cmd.add_argument("--seed", type=int, default=default(mix, "seed"), help="seed of the episode draws")
    cmd.set_defaults(
        func=lambda a: mix(a.expert, a.random, a.dataset_id, a.random_ratio, a.size, a.seed, a.force),
    )

    cmd = commands.add_parser(
        "subset", formatter_class=shown, parents=[output], help="random episodes of a dataset, exact size"
    )
    cmd.add_argument("source_id", help="id of the dataset to draw episodes from")
    cmd.add_argument("--size", type=int, default=default(subset, "size"), help="number of transitions")
    cmd.add_argument("--seed", type=int, default=default(subset, "seed"), help="seed of the episode draws")
    cmd.set_defaults(func=lambda a: subset(a.source_id, a.dataset_id, a.size, a.seed, a.force))

    cmd = commands.add_parser(
        "combine", formatter_class=shown, parents=[output], help="concatenate datasets (e.g. medium-expert)"
    )
    cmd.add_argument("source_ids", nargs="+", help="ids of the datasets, in order")
    cmd.set_defaults(func=lambda a: combine(a.source_ids, a.dataset_id, a.force))

    cmd = commands.add_parser(
        "replay", formatter_class=shown, parents=[output, refs], help="an SB3 replay buffer as a dataset"
    )
    cmd.add_argument("buffer", help="replay buffer .pkl saved by train-behavior --save-replay-buffer")
    cmd.add_argument("--env", default=default(replay, "env_id"), help="environment id the buffer was filled in")
    cmd.set_defaults(
        func=lambda a: replay(a.buffer, a.dataset_id, a.env, a.ref_min_score, a.ref_max_score, a.force),
    )

    cmd = commands.add_parser(
        "hopper-recipe", formatter_class=shown, parents=[common], help="build the Hopper-v5 benchmark datasets"
    )
    cmd.add_argument(
        "--behavior-dir", default=default(hopper_recipe, "behavior_dir"), help="folder of hopper-v5-<steps>.zip"
    )
    cmd.add_argument("--size", type=int, default=default(hopper_recipe, "size"), help="transitions of each level")
    cmd.add_argument(
        "--namespace",
        default=default(hopper_recipe, "namespace"),
        help="Minari namespace of the ids: <namespace>/hopper/<level>-v0",
    )
    cmd.add_argument(
        "--seed",
        type=int,
        default=default(hopper_recipe, "seed"),
        help="base seed: collections seed, seed + n_envs, ...",
    )
    cmd.add_argument(
        "--random-ratios",
        type=float,
        nargs="+",
        default=default(hopper_recipe, "random_ratios"),
        help="expert-random mixes",
    )
    cmd.add_argument(
        "--subset-fractions",
        type=float,
        nargs="+",
        default=default(hopper_recipe, "subset_fractions"),
        help="medium subsets",
    )
    cmd.add_argument(
        "--medium-steps",
        type=int,
        default=default(hopper_recipe, "medium_steps"),
        help="checkpoint of the medium policy",
    )
    cmd.add_argument(
        "--expert-steps",
        type=int,
        default=default(hopper_recipe, "expert_steps"),
        help="checkpoint of the expert policy",
    )
    cmd.add_argument(
        "--replay-steps",
        type=int,
        nargs="+",
        default=default(hopper_recipe, "replay_steps"),
        help="checkpoints rolled out for medium-replay when the medium one saved no replay buffer",
    )
    cmd.add_argument(
        "--n-envs", type=int, default=default(hopper_recipe, "n_envs"), help="environments stepped together"
    )
    cmd.add_argument("--force", action="store_true", help="replace existing datasets")
    cmd.set_defaults(
        func=lambda a: hopper_recipe(
            a.behavior_dir,
            a.size,
            a.namespace,
            a.seed,
            a.random_ratios,
            a.subset_fractions,
            a.medium_steps,
            a.expert_steps,
            a.replay_steps,
            n_envs=a.n_envs,
            force=a.force,
        )
    )
    return parser


def main(argv: Sequence[str] | None = None) -> None:
    """
    Run a dataset command, with a one-line error and no traceback on failure.

    A bad input (malformed id, existing dataset without ``--force``, missing file, damaged source) exits with
    status 2; a busy id (another live build of it) or a failed write (disk full, read-only) exits with status 1;
    Ctrl-C exits with status 130.
    The clean-up of an earlier interrupted build is reported on stderr (``WARNING: ...``).

    :param argv: Command line arguments (default: ``sys.argv[1:]``).
    """
    parser = make_parser()
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.exit(2, f"error: --threads {args.threads} must be at least 1\n")
    th.set_num_threads(args.threads)
    logging.basicConfig(format="%(levelname)s: %(message)s")
    try:
        result = args.func(args)
    except (ValueError, FileExistsError, FileNotFoundError) as error:
        parser.exit(2, f"error: {error}\n")
    except (DatasetBusyError, OSError) as error:
        parser.exit(1, f"error: {error}\n")
    except KeyboardInterrupt:  # the build's staging folder is already removed, its lock released
        target = getattr(args, "dataset_id", None)
        unchanged = f": {target} was not published (a previous version, if any, is unchanged)" if target else ""
        parser.exit(130, f"interrupted{unchanged}\n")
    if isinstance(result, MinariDataset):
        print(f"{result.id}: {result.total_episodes} episodes, {result.total_steps} transitions")
    elif isinstance(result, dict):
        print("\n".join(f"{level}: {dataset_id}" for level, dataset_id in result.items()))
    else:
        print(result)


if __name__ == "__main__":
    main()
