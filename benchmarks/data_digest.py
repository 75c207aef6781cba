"""A digest of a stored Minari dataset's transitions, to tell whether data rebuilt on a fresh machine is the data a
stopped grid cell trained on (a cell goes on from its last model, so its data must be the same).

    MINARI_DATASETS_PATH=/work/data/minari python -m benchmarks.data_digest bench1m/hopper/medium-v0

The SHA-256 runs over every episode's observations, actions, rewards, terminations and truncations, in order, as
Minari's reader returns them. The digest is printed and appended to ``--out`` (JSON lines) with the episode and
transition counts; ``--expect`` fails, naming both digests, when it differs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

import minari
import numpy as np

from sb3_dasp.common.atomic import atomic_append
from sb3_dasp.datasets import resolve_dataset


def digest(dataset: minari.MinariDataset) -> dict:
    """The dataset's id, episodes, transitions and SHA-256 of its transitions.

    :param dataset: the dataset
    :return: the row
    """
    sha = hashlib.sha256()
    transitions = 0
    for episode in dataset.iterate_episodes():
        for array in (
            episode.observations,
            episode.actions,
            episode.rewards,
            episode.terminations,
            episode.truncations,
        ):
            sha.update(np.ascontiguousarray(array).tobytes())
        transitions += len(episode.actions)
    return {
        "dataset": dataset.spec.dataset_id,
        "episodes": dataset.total_episodes,
        "transitions": transitions,
        "sha256": sha.hexdigest(),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", help="id of a locally stored Minari dataset")
    parser.add_argument("--expect", help="the SHA-256 it must have (exit 1 otherwise)")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "data_digest.jsonl"))
    args = parser.parse_args(argv)
    row = {
        **digest(resolve_dataset(args.dataset, download=False)),
        "datasets_path": os.environ.get("MINARI_DATASETS_PATH"),
    }
    print(json.dumps(row))
    atomic_append(args.out, json.dumps(row) + "\n")
    if args.expect is not None and row["sha256"] != args.expect:
        sys.exit(f"{args.dataset}: sha256 {row['sha256']}, not the expected {args.expect}: other data")
    return row


if __name__ == "__main__":
    main()
