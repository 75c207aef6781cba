#!/usr/bin/env bash
# Stop 14: SAC-N on normalised states (as RORL's SAC-10 command, --norm_input), the baseline beside
# lineage-30k-stop14's RORL: seed 0, 30k steps, one cell with both cores, fp32 (EPYC VM).
set -x
cd /tmp/grid-wt  # a worktree of the commit, so that edits in /work/main do not reach the workers
export MINARI_DATASETS_PATH=/work/data/minari
/work/main/.venv/bin/python -m benchmarks.run --datasets bench100k/hopper/medium-v0 \
  --configs sacn-norm --seeds 0 --budget 30000 --eval-freq 3000 --eval-episodes 5 \
  --precision auto --workers 1 --threads 2 --out /work/main/benchmarks/results/lineage-30k-stop14
