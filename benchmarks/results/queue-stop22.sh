#!/usr/bin/env bash
# Stop 22, for this and the next sessions: every cell still missing for #13 and #17, in the order they are wanted,
# each from its last evaluation when a session ended it (a finished cell is skipped), so every session runs this same
# command: `setsid nohup bash benchmarks/results/queue-stop22.sh >> benchmarks/results/queue-stop17.log 2>&1 &`.
# It replaces queue-stop21.sh (kept as a record): the authors' model runs at 2.2 steps/s here (width 750, three
# networks beside the critics), against about 7 for the residual model, so its three seeds at 60k steps would take
# some 22 hours. #17's default is chosen between the two variants that pass the validity study (the residual model
# at dasp_alpha 1, the authors' model), on 3 seeds each at the issue's minimum budget first: 30k steps, the seeds the
# residual model lacks and the authors' three, then `benchmarks.at_step` compares every cell at step 30000 (seed 0 of
# the residual model ran to 60k; a cell's first 30k steps do not depend on its budget). Then every cell goes on to
# 60k with --extend, as if it had had that budget from the start, and the folder's analysis runs once all are there.
# All on the 2-core EPYC VM in fp32, one 2-thread cell at a time (nothing else beside it), K = 2:
# - Hopper medium (1M transitions): DASP in lineage-1m-dasp, the paper's model pretrained 30k steps (the authors'
#   model trains jointly from the first step); SAC-N seeds 1-2 beside seed 0 in lineage-1m-stop15;
# - #13's K = 20 learning run: RORL at the authors' K on the 1M medium data, 30k steps (about 14 hours here);
# - Hopper medium-expert (2M transitions, results/build_me1m-stop17.sh) in lineage-1m-me, 30k pretraining steps.
# After the cells of a folder at 60k, when one finished since its last analysis: the folder's report (--report-only),
# q_quality, OOS-MuJoCo perturbed at step 500 and 200, and term_scale on each finished DASP cell. A failed analysis
# is logged, not fatal.
set -ex
cd /tmp/grid-wt  # a worktree of the commit, so that edits in /work/main do not reach the workers
export MINARI_DATASETS_PATH=/work/data/minari
common=(--budget 60000 --eval-freq 3000 --eval-episodes 5 --precision auto --workers 1 --threads 2)
run() { /work/main/.venv/bin/python -m benchmarks.run "${common[@]}" "$@"; }
out=/work/main/benchmarks/results
base=(--datasets bench1m/hopper/medium-v0 --pretrain-steps 3000 --out $out/lineage-1m-stop15)
dasp=(--datasets bench1m/hopper/medium-v0 --pretrain-steps 30000 --out $out/lineage-1m-dasp)
me=(--datasets bench1m/hopper/medium-expert-v0 --pretrain-steps 30000 --out $out/lineage-1m-me)
k20=(--datasets bench1m/hopper/medium-v0 --budget 30000 --out $out/lineage-1m-k20)  # the later --budget wins
analyse() {  # analyse FOLDER_ARGS_NAME CONFIG...: the folder given by the array named first, its configurations
  local -n args=$1
  shift
  local folder=${args[-1]} py=/work/main/.venv/bin/python
  [ -z "$(find "$folder/cells" -name result.json -newer "$folder/q_quality-60k.md" 2>/dev/null)" ] \
    && [ -e "$folder/q_quality-60k.md" ] && return 0
  run --configs "$@" --seeds 0 1 2 "${args[@]}" --report-only >/dev/null || echo "analyse: report failed"
  $py -m benchmarks.q_quality "$folder" --configs "$@" --episodes 5 --overwrite --out "$folder/q_quality-60k.md" \
    || echo "analyse: q_quality failed"
  for step in 500 200; do
    $py -m benchmarks.oos_eval "$folder" --start-step $step --episodes 10 --configs "$@" --overwrite \
      || echo "analyse: oos_eval at step $step failed"
  done
  local zips=() config cell
  for config in "$@"; do
    for cell in "$folder"/cells/*/"$config"/seed*; do
      if [[ $config == dasp* && -e $cell/result.json ]]; then zips+=("$cell/last_model.zip"); fi
    done
  done
  if [ ${#zips[@]} -gt 0 ]; then  # the DASP terms' weights on each finished DASP cell (results/term_scale.jsonl)
    $py -m benchmarks.term_scale --dataset "${args[1]}" --models "${zips[@]}" || echo "analyse: term_scale failed"
  fi
}
variants=(dasp-a1-k2-res dasp-k2-authors dasp-k2-res dasp-k2)
# 1. #17's decision cells at 30k steps, then every cell of the folder and RORL's compared at step 30000
run --configs dasp-a1-k2-res --seeds 1 2 "${dasp[@]}" --budget 30000
run --configs dasp-k2-authors --seeds 0 1 2 "${dasp[@]}" --budget 30000
/work/main/.venv/bin/python -m benchmarks.at_step $out/lineage-1m-dasp $out/lineage-1m-stop15 --step 30000 \
  --configs dasp-a1-k2-res dasp-k2-authors dasp-k2-res rorl-k2 sacn-norm --overwrite \
  --out $out/lineage-1m-dasp/at_step-30k.md || echo "at_step failed"
# 2. SAC-N's seeds 1-2 (#13's three-seed q_quality)
run --configs sacn-norm --seeds 1 2 "${base[@]}"
analyse base rorl-k2 sacn-norm
# 3. the decision cells on to 60k steps, then the folder's analysis
run --configs dasp-a1-k2-res dasp-k2-authors --seeds 0 1 2 "${dasp[@]}" --extend
analyse dasp "${variants[@]}"
# 4. the rest, as queue-stop21.sh had it
run --configs dasp-k2 --seeds 0 "${dasp[@]}"
analyse dasp "${variants[@]}"
run --configs rorl-k20 --seeds 0 "${k20[@]}"  # about 14 hours here: five sessions or so
run --configs dasp-a1-k2-res dasp-k2-authors dasp-k2 rorl-k2 --seeds 0 "${me[@]}"
run --configs dasp-a1-k2-res dasp-k2-authors --seeds 1 2 "${me[@]}"
analyse me dasp-a1-k2-res dasp-k2-authors dasp-k2 rorl-k2
run --configs dasp-k2-res --seeds 1 2 "${dasp[@]}"
analyse dasp "${variants[@]}"
