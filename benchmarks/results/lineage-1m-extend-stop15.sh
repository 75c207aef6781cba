#!/usr/bin/env bash
# Stop 15: stop 15's 1M-transition RORL cell (K=2, seed 0) taken on from 30k steps toward 60k with --extend, in the
# remaining minutes of the session; a later session runs the same command to go on from its last evaluation.
# The cell ran on code that kept no random streams: the continuation is valid, not bit-identical to one long run.
set -x
cd /tmp/grid-wt  # a worktree of the commit, so that edits in /work/main do not reach the workers
export MINARI_DATASETS_PATH=/work/data/minari
/work/main/.venv/bin/python -m benchmarks.run --datasets bench1m/hopper/medium-v0 \
  --configs rorl-k2 --seeds 0 --budget 60000 --eval-freq 3000 --eval-episodes 5 \
  --pretrain-steps 3000 --precision auto --workers 1 --threads 2 --extend \
  --out /work/main/benchmarks/results/lineage-1m-stop15
