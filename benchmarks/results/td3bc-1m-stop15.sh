#!/usr/bin/env bash
# Stop 15: TD3+BC (d3rlpy, the anchors extra, in its own venv) on the 1M-transition Hopper medium data, at the RORL
# cell's settings and into its --out, so that results.md holds both. Seed 0, 30k steps, both cores (EPYC VM).
# The venv: python3 -m venv /work/td3bc-venv && /work/td3bc-venv/bin/pip install torch==2.13.0 ".[anchors]"
set -x
cd /tmp/grid-wt  # the RORL cell's worktree
export MINARI_DATASETS_PATH=/work/data/minari
/work/td3bc-venv/bin/python -m benchmarks.run --datasets bench1m/hopper/medium-v0 \
  --configs td3bc --seeds 0 --budget 30000 --eval-freq 3000 --eval-episodes 5 \
  --pretrain-steps 3000 --precision auto --workers 1 --threads 2 --out /work/main/benchmarks/results/lineage-1m-stop15
