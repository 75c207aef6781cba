#!/usr/bin/env bash
# Stop 13: the issue-13 grid's missing cells (RORL and DASP K=2 seeds 0-2, SACN seeds 1-2), on the current code.
set -x
cd /tmp/grid-wt  # a worktree of the commit, so that edits in /work/main do not reach the workers
export MINARI_DATASETS_PATH=/work/data/minari
/work/main/.venv/bin/python -m benchmarks.run --datasets bench100k/hopper/medium-v0 \
  --configs rorl-k2 dasp-k2 sacn --seeds 0 1 2 --budget 30000 --eval-freq 3000 --eval-episodes 5 \
  --pretrain-steps 3000 --precision auto --workers 2 --out /work/main/benchmarks/results/lineage-30k
