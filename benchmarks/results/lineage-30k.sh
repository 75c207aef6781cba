#!/usr/bin/env bash
# The issue-13 evidence grid: SACN, RORL and DASP (K=2) and TD3+BC on the 100k Hopper medium data, 30k steps.
set -x
cd /tmp/grid-wt
export MINARI_DATASETS_PATH=/work/data/minari
OUT=/work/main/benchmarks/results/lineage-30k
for seed in 0 1 2; do
  /work/main/.venv/bin/python -m benchmarks.run --datasets bench100k/hopper/medium-v0 \
    --configs sacn rorl-k2 dasp-k2 td3bc --seeds $seed --budget 30000 --eval-freq 3000 --eval-episodes 5 \
    --pretrain-steps 3000 --precision auto --workers 2 --out $OUT
done
