#!/usr/bin/env bash
# Stop 21, for this and the next sessions: every cell still missing for #13 and #17, in the order they are wanted,
# each from its last evaluation when a session ended it (a finished cell is skipped), so every session runs this same
# command: `setsid nohup bash benchmarks/results/queue-stop21.sh >> benchmarks/results/queue-stop17.log 2>&1 &`.
# It replaces queue-stop20.sh (kept as a record) with the same cells in another order and one configuration changed:
# DASP with the residual forward model at dasp_alpha 1 (`dasp-a1-k2-res`) learned better than at the preset's
# alpha 10 (`dasp-k2-res`) on seed 0 (RESULTS.md, "DASP at alpha 1"), so alpha 1 takes alpha 10's place: its seeds
# 1-2 and the authors' model's seeds 1-2 come right after the authors' seed 0, the two variants that pass the
# validity study, which #17's default is chosen between; alpha 1 is the residual variant of the medium-expert grid;
# alpha 10's seeds 1-2 come last. The paper's latent model (fails validity) still gets its seed 0 on each dataset.
# All on the 2-core EPYC VM in fp32, one 2-thread cell at a time (nothing else beside it; two 1-thread cells are no
# faster: RESULTS.md, "Speed"), K = 2, 60k steps unless said otherwise:
# - Hopper medium (1M transitions): SAC-N seeds 1-2 beside seed 0 in lineage-1m-stop15 (3k pretraining steps that
#   it does not use); DASP in lineage-1m-dasp, the paper's model pretrained 30k steps;
# - #13's K = 20 learning run: RORL at the authors' K on the 1M medium data, 30k steps (lineage-1m-k20), against
#   the K = 2 cells' evaluations at 30k, for the CPU preset's question (about 14 hours here);
# - Hopper medium-expert (2M transitions, results/build_me1m-stop17.sh) in lineage-1m-me, its preset, 30k
#   pretraining steps: the three DASP variants and RORL, seed 0, then the variants' seeds 1-2.
# After the cells of a folder, when one finished since its last analysis (and never beside a cell): the folder's
# report of every cell wanted there (--report-only), q_quality, and OOS-MuJoCo perturbed at step 500 (the published
# protocol) and 200 (where policies at the data's level still run), and term_scale on each finished DASP cell. A failed
# analysis is logged, not fatal.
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
run --configs dasp-a1-k2-res dasp-k2-authors --seeds 0 "${dasp[@]}"
analyse dasp "${variants[@]}"
run --configs dasp-a1-k2-res dasp-k2-authors --seeds 1 2 "${dasp[@]}"
analyse dasp "${variants[@]}"
run --configs sacn-norm --seeds 1 2 "${base[@]}"
analyse base rorl-k2 sacn-norm
run --configs dasp-k2 --seeds 0 "${dasp[@]}"
analyse dasp "${variants[@]}"
run --configs rorl-k20 --seeds 0 "${k20[@]}"  # about 14 hours here: five sessions or so
run --configs dasp-a1-k2-res dasp-k2-authors dasp-k2 rorl-k2 --seeds 0 "${me[@]}"
run --configs dasp-a1-k2-res dasp-k2-authors --seeds 1 2 "${me[@]}"
analyse me dasp-a1-k2-res dasp-k2-authors dasp-k2 rorl-k2
run --configs dasp-k2-res --seeds 1 2 "${dasp[@]}"
analyse dasp "${variants[@]}"
