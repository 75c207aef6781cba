#!/usr/bin/env bash
# Replaced by queue-stop19.sh in stop 19; kept as the record of what ran until then.
# Stop 18, for this and the next sessions: stop 17's queue (the 1M Hopper-medium cells of #13 and #17), then #17's
# cells on the 2M Hopper medium-expert data (results/build_me1m-stop17.sh), each from its last evaluation when a
# session ended it (a finished cell is skipped), so every session runs this same command:
# `setsid nohup bash benchmarks/results/queue-stop18.sh >> benchmarks/results/queue-stop17.log 2>&1 &`.
# All on the 2-core EPYC VM in fp32, one 2-thread cell at a time (nothing else beside it), K = 2, 60k steps; the
# medium-expert cells take the hopper-medium-expert preset and, as on medium, the paper's model pretrained 30k steps:
# - seed 0 of the three DASP variants (residual forward model, the authors' model, the latent forward model), then
#   RORL seed 0 beside them;
# - seeds 1 and 2 of the three variants.
set -ex
bash /work/main/benchmarks/results/queue-stop17.sh
cd /tmp/grid-wt  # a worktree of the commit, so that edits in /work/main do not reach the workers
export MINARI_DATASETS_PATH=/work/data/minari
common=(--datasets bench1m/hopper/medium-expert-v0 --budget 60000 --eval-freq 3000 --eval-episodes 5
  --precision auto --workers 1 --threads 2 --pretrain-steps 30000 --out /work/main/benchmarks/results/lineage-1m-me)
run() { /work/main/.venv/bin/python -m benchmarks.run "${common[@]}" "$@"; }
run --configs dasp-k2-res dasp-k2-authors dasp-k2 rorl-k2 --seeds 0
run --configs dasp-k2-res dasp-k2-authors dasp-k2 --seeds 1 2
