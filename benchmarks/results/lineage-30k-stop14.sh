#!/usr/bin/env bash
# Stop 14: RORL (K=2) with the states normalised as RORL's published commands do (--norm_input; the presets now set
# normalize_observations=True), otherwise stop 13's run: seed 0, 30k steps, one cell with both cores, fp32 (EPYC VM).
set -x
cd /tmp/grid-wt  # a worktree of the commit, so that edits in /work/main do not reach the workers
export MINARI_DATASETS_PATH=/work/data/minari
/work/main/.venv/bin/python -m benchmarks.run --datasets bench100k/hopper/medium-v0 \
  --configs rorl-k2 --seeds 0 --budget 30000 --eval-freq 3000 --eval-episodes 5 \
  --pretrain-steps 3000 --precision auto --workers 1 --threads 2 --out /work/main/benchmarks/results/lineage-30k-stop14
