#!/usr/bin/env bash
# Stop 15: stop 14's RORL (K=2) run on normalised states, with only the data changed: 1M Hopper medium transitions
# (bench1m, the same 125k-step behaviour checkpoint, seed 1) instead of 100k, so that 30k steps of 256 are 7.7
# passes over the data instead of 77. Seed 0, 30k steps, one cell with both cores, fp32 (EPYC VM).
set -x
cd /tmp/grid-wt  # a worktree of the commit, so that edits in /work/main do not reach the workers
export MINARI_DATASETS_PATH=/work/data/minari
/work/main/.venv/bin/python -m benchmarks.run --datasets bench1m/hopper/medium-v0 \
  --configs rorl-k2 --seeds 0 --budget 30000 --eval-freq 3000 --eval-episodes 5 \
  --pretrain-steps 3000 --precision auto --workers 1 --threads 2 --out /work/main/benchmarks/results/lineage-1m-stop15
