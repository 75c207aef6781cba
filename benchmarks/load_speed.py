"""Time to fill the offline replay buffer from a Minari dataset, and its memory against the raw transitions.

    MINARI_DATASETS_PATH=/work/data/minari python -m benchmarks.load_speed local/hopper/medium-v0
    python -m benchmarks.load_speed --synthetic 1000000 --episode-length 22 --compare-minari

``--synthetic N`` first writes N random Hopper-sized transitions (float64 observations, as Hopper-v5 stores them)
with Minari's writer into a temporary directory, in episodes of ``--episode-length`` steps: 22 is the mean length
of a random Hopper policy's episodes, 1000 that of a good policy. ``--compare-minari`` also times Minari's own
episode reader (``iterate_episodes``) over the same dataset: the buffer reads HDF5 files directly and takes that
reader for the other formats. The raw size is that of the float32 transitions (s, a, r, s', done); the ratio is the
buffer's arrays over it. The figures are printed and appended to ``--out`` (JSON lines); the recorded ones are in
``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import minari
import numpy as np

from benchmarks.common import hopper_sized_dataset, machine_description, minari_datasets_path
from sb3_dasp.common.atomic import atomic_append
from sb3_dasp.common.buffers import OfflineReplayBuffer
from sb3_dasp.datasets import resolve_dataset


def measure(dataset: minari.MinariDataset, compare_minari: bool) -> dict:
    """Seconds to fill the buffer (and, optionally, for Minari's reader to go through the episodes), and memory."""
    start = time.perf_counter()
    buffer = OfflineReplayBuffer.from_dataset(dataset)
    seconds = time.perf_counter() - start
    n = buffer.size()
    obs_dim, act_dim = int(np.prod(buffer.obs_shape)), buffer.action_dim
    raw = n * 4 * (2 * obs_dim + act_dim + 2)
    arrays = (buffer.observations, buffer.next_observations, buffer.actions, buffer.rewards, buffer.dones)
    held = sum(a.nbytes for a in arrays) + buffer.timeouts.nbytes
    result = {
        "transitions": n,
        "episodes": dataset.total_episodes,
        "seconds": round(seconds, 2),
        "memory_ratio": round(held / raw, 3),
    }
    if compare_minari:
        start = time.perf_counter()
        for _ in dataset.iterate_episodes():
            pass
        result["minari_iterate_episodes_seconds"] = round(time.perf_counter() - start, 2)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", nargs="?", help="id of a locally stored Minari dataset (or use --synthetic)")
    parser.add_argument("--synthetic", type=int, default=0, help="write this many random transitions first")
    parser.add_argument("--episode-length", type=int, default=22, help="episode length of --synthetic")
    parser.add_argument("--compare-minari", action="store_true", help="also time Minari's iterate_episodes")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "load_speed.jsonl"))
    args = parser.parse_args()
    if (args.dataset is None) == (args.synthetic == 0):
        parser.error("give either a dataset id or --synthetic N")
    if args.synthetic and not 1 <= args.episode_length <= args.synthetic:
        parser.error(f"--episode-length {args.episode_length} must be between 1 and --synthetic {args.synthetic}")

    result: dict = {
        "command": "python -m benchmarks.load_speed "
        + (args.dataset or f"--synthetic {args.synthetic} --episode-length {args.episode_length}")
        + (" --compare-minari" if args.compare_minari else ""),
        "dataset": args.dataset or f"synthetic, episodes of {args.episode_length} steps",
    }
    with tempfile.TemporaryDirectory() as root:
        if args.synthetic:
            with minari_datasets_path(root):
                start = time.perf_counter()
                dataset = hopper_sized_dataset(args.synthetic, episode_length=args.episode_length)
                result["write_seconds"] = round(time.perf_counter() - start, 1)
        else:
            dataset = resolve_dataset(args.dataset, download=False)
        result.update(measure(dataset, args.compare_minari))
    result["machine"] = machine_description()
    print(json.dumps(result))
    atomic_append(args.out, json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
