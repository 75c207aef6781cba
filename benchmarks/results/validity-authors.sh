#!/usr/bin/env bash
# issue 17: the validity study (Table 4) for the authors' DASP model, 2 seeds on normalised states (as the package
# feeds it) and one on raw states (as their code feeds it). SEEDS / RAW_SEEDS pick the seeds; ~35 min of a core each.
set -x
cd /work/main
export MINARI_DATASETS_PATH=/work/data/minari OMP_NUM_THREADS=1
PY=/work/main/.venv/bin/python
for seed in ${SEEDS-0 1}; do
  $PY -m benchmarks.validity --behavior-dir ../shared/behavior --size 200000 --pretrain-steps 30000 --n-states 2000 \
    --dasp-model authors --seed "$seed" --out "benchmarks/results/validity-authors-seed$seed.json"
done
for seed in ${RAW_SEEDS-0}; do
  $PY -m benchmarks.validity --behavior-dir ../shared/behavior --size 200000 --pretrain-steps 30000 --n-states 2000 \
    --dasp-model authors --raw-states --seed "$seed" --out "benchmarks/results/validity-authors-raw-seed$seed.json"
done
