"""Collection speed of ``sb3_dasp.datasets.collect``: transitions per second, written to disk included.

Usage: ``python -m benchmarks.collect_speed [--policy medium] [--size 100000] [--n-envs 8 16]``. Prints one line per
vector size and appends them, with the command and the machine, to ``benchmarks/results/collect_speed.txt``.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import tempfile
import time
from pathlib import Path

import torch as th

from benchmarks.common import machine_description, minari_datasets_path
from sb3_dasp.common.atomic import atomic_append
from sb3_dasp.datasets import collect


def main() -> None:
    """Time the collections and record them."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--policy", default="medium", help="'random', a shipped level or an SB3 SAC / actor zip")
    parser.add_argument("--size", type=int, default=100_000, help="transitions per collection")
    parser.add_argument("--n-envs", type=int, nargs="+", default=[16], help="vector sizes to time")
    parser.add_argument("--threads", type=int, default=1, help="PyTorch CPU threads")
    parser.add_argument(
        "--out", default=str(Path(__file__).parent / "results" / "collect_speed.txt"), help="file the lines go to"
    )
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    lines = [
        f"# {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}: python {shlex.join(sys.argv)}",
        machine_description(),
    ]
    with tempfile.TemporaryDirectory() as folder, minari_datasets_path(folder):
        for n_envs in args.n_envs:
            start = time.perf_counter()
            dataset = collect(args.env, f"bench/collect-{n_envs}-v0", args.policy, size=args.size, n_envs=n_envs)
            seconds = time.perf_counter() - start
            rate = dataset.total_steps / seconds
            lines.append(
                f"{args.env} policy={args.policy} n_envs={n_envs} threads={args.threads}: {dataset.total_steps} "
                f"transitions ({dataset.total_episodes} episodes) in {seconds:.1f} s = {rate:.0f} transitions/s"
            )
            print(lines[-1], flush=True)
    atomic_append(args.out, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
