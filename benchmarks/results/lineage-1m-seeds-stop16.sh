#!/usr/bin/env bash
# Stop 16, for the next sessions: seeds 1 and 2 of the 1M-transition RORL cell (K=2, hopper-medium preset, fp32),
# at the budget and settings seed 0 reached 60k with, into the same --out; about 3.3 hours per seed on the 2-core
# EPYC VM, so each goes on from its last evaluation when this command is run again in a later session. Seed 0 ran
# on the code before ffc96fc (entropy coefficient from after its update; negligible, RESULTS Fidelity).
set -x
cd /tmp/grid-wt  # a worktree of the commit, so that edits in /work/main do not reach the workers
export MINARI_DATASETS_PATH=/work/data/minari
/work/main/.venv/bin/python -m benchmarks.run --datasets bench1m/hopper/medium-v0 \
  --configs rorl-k2 --seeds 1 2 --budget 60000 --eval-freq 3000 --eval-episodes 5 \
  --pretrain-steps 3000 --precision auto --workers 1 --threads 2 \
  --out /work/main/benchmarks/results/lineage-1m-stop15
