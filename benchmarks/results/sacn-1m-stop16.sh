#!/usr/bin/env bash
# Stop 16: SAC-N (10 critics, normalised states, as RORL's SAC-10 command) on the 1M Hopper medium transitions, seed 0,
# at the RORL cell's budget (60k) and settings, in the same --out, for the same-budget comparison #13 asks for.
# Started after the RORL cell's extension ends; a later session runs the same command to go on from its last evaluation.
set -x
cd /tmp/grid-wt  # a worktree of the commit, so that edits in /work/main do not reach the workers
export MINARI_DATASETS_PATH=/work/data/minari
/work/main/.venv/bin/python -m benchmarks.run --datasets bench1m/hopper/medium-v0 \
  --configs sacn-norm --seeds 0 --budget 60000 --eval-freq 3000 --eval-episodes 5 \
  --pretrain-steps 3000 --precision auto --workers 1 --threads 2 \
  --out /work/main/benchmarks/results/lineage-1m-stop15
