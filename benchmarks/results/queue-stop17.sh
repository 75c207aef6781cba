#!/usr/bin/env bash
# Stop 17, for this and the next sessions: the 1M-transition Hopper-medium cells still missing for #13 and #17, in
# the order they are wanted, each from its last evaluation when a session ended it (a finished cell is skipped), so
# every session runs this same command: `setsid nohup bash benchmarks/results/queue-stop17.sh > LOG 2>&1 &`.
# All on the 2-core EPYC VM in fp32, one 2-thread cell at a time (nothing else beside it), K = 2, 60k steps.
# - RORL seeds 1 and 2 (about 3.3 hours each) and SAC-N seeds 1 and 2 (about 75 minutes each) beside seed 0's
#   cells in lineage-1m-stop15 (the same settings, 3k pretraining steps that neither uses);
# - DASP on the RORL base (about 4 hours each) in lineage-1m-dasp: the paper's model pretrained 30k steps as in the
#   validity study (residual forward model first: the variant that passes it), then the authors' model and the
#   latent forward model.
set -ex
cd /tmp/grid-wt  # a worktree of the commit, so that edits in /work/main do not reach the workers
export MINARI_DATASETS_PATH=/work/data/minari
common=(--datasets bench1m/hopper/medium-v0 --budget 60000 --eval-freq 3000 --eval-episodes 5 --precision auto
  --workers 1 --threads 2)
run() { /work/main/.venv/bin/python -m benchmarks.run "${common[@]}" "$@"; }
base=(--pretrain-steps 3000 --out /work/main/benchmarks/results/lineage-1m-stop15)
dasp=(--pretrain-steps 30000 --out /work/main/benchmarks/results/lineage-1m-dasp)
run --configs rorl-k2 --seeds 1 "${base[@]}"
run --configs dasp-k2-res --seeds 0 "${dasp[@]}"
run --configs rorl-k2 --seeds 2 "${base[@]}"
run --configs sacn-norm --seeds 1 2 "${base[@]}"
run --configs dasp-k2-authors dasp-k2 --seeds 0 "${dasp[@]}"
run --configs dasp-k2-res --seeds 1 2 "${dasp[@]}"
