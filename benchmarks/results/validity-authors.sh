#!/usr/bin/env bash
# issue 17: the validity study (Table 4) for the authors' DASP model, 2 seeds
set -x
cd /work/main
export MINARI_DATASETS_PATH=/work/data/minari OMP_NUM_THREADS=1
PY=/tmp/ci-clone/.venv/bin/python
for seed in 0 1; do
  $PY -m benchmarks.validity --behavior-dir ../shared/behavior --size 200000 --pretrain-steps 30000 --n-states 2000 \
    --dasp-model authors --seed $seed --out benchmarks/results/validity-authors-seed$seed.json
done
#!/usr/bin/env bash
# issue 17: the validity study (Table 4) for the authors' DASP model on raw states, as their code feeds it
set -x
cd /work/main
export MINARI_DATASETS_PATH=/work/data/minari OMP_NUM_THREADS=1
/tmp/ci-clone/.venv/bin/python -m benchmarks.validity --behavior-dir ../shared/behavior --size 200000 \
  --pretrain-steps 30000 --n-states 2000 --dasp-model authors --raw-states --seed 0 \
  --out benchmarks/results/validity-authors-raw-seed0.json
