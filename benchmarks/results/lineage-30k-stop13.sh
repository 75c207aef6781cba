#!/usr/bin/env bash
# Stop 13: RORL (K=2) on the 100k Hopper medium data after the two fidelity fixes (OOD term averaged over members,
# actor log std clamped to [-5, 2]): seed 0, 30k steps, one cell with both cores (the AMD EPYC VM runs fp32 only).
set -x
cd /tmp/grid-wt  # a worktree of the commit, so that edits in /work/main do not reach the workers
export MINARI_DATASETS_PATH=/work/data/minari
/work/main/.venv/bin/python -m benchmarks.run --datasets bench100k/hopper/medium-v0 \
  --configs rorl-k2 --seeds 0 --budget 30000 --eval-freq 3000 --eval-episodes 5 \
  --pretrain-steps 3000 --precision auto --workers 1 --threads 2 --out /work/main/benchmarks/results/lineage-30k-stop13
