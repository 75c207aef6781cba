#!/usr/bin/env bash
# Stop 32, for the next sessions (replaces queue-stop31.sh, kept as a record; the same cells in the same order,
# so a cell that script stopped goes on here from its last evaluation; a finished cell is skipped), with one step
# added: 3b, #17's raw-state check (the DASP README trains without --norm_input: RESULTS, Fidelity, stop 32), the
# two DASP models on the 1M medium data with the presets' normalisation off, seed 0 each, two at a time, from a third
# worktree of b0b5429 (the first commit with the grid's -raw suffix). Every session runs this same command, from
# /work/main (a copy runs, so that edits here do not reach the running script):
#   cp benchmarks/results/queue-stop32.sh /tmp/ && \
#     setsid nohup bash /tmp/queue-stop32.sh >> benchmarks/results/queue-stop17.log 2>&1 &
# It adds the three worktrees it runs from when they are missing
# (never edit queue-stop17.log in place while it runs, as `sed -i` does: the queue would go on writing to the old,
# deleted file). From queue-stop31.sh: the cells none of whose steps had run at stop 31 and that come in twos
# (medium-expert seeds 1 and 2) run two at a time, one thread each (`two`): on this VM two one-thread DASP K = 2
# steppers together make 8.2 steps/s against one two-thread stepper's 7.2 (benchmarks/RESULTS.md, Stop 31).
# A cell keeps the thread count it started with (the grid refuses to resume it with another), so their extension to
# 60k runs two at a time too, and seed 0's alone on two threads.
# Since f9496a9 Q smoothing back-propagates through each state's worst perturbation only (the same loss and
# gradients, a K = 20 step about 1.4 times faster here); its rounding differs from the earlier code's, so each cell
# keeps the code it started on:
# - step 1, #17's decision cells on Hopper medium, all started on b3ece92 (and dasp-a1-k2-res seed 0's second run,
#   whose check against its first run needs the same code), with their analyses: from /tmp/grid-wt (b3ece92);
#   and in step 5 the same cells on to 60k;
# - step 3b's raw-state cells: from /tmp/grid-wt-32 (b0b5429), the first commit with the -raw suffix;
# - every other cell: from /tmp/grid-wt-26 (a worktree of f9496a9).
# All on the 2-core EPYC VM in fp32, K = 2 but the k20 cells:
# - Hopper medium (1M transitions): DASP in lineage-1m-dasp, the paper's model pretrained 30k steps (the authors'
#   model trains jointly from the first step); SAC-N seeds 1-2 beside seed 0 in lineage-1m-stop15;
# - Hopper medium-expert (2M transitions, results/build_me1m-stop17.sh) in lineage-1m-me, 30k pretraining steps;
# - K = 20 on the 1M medium data in lineage-1m-k20: RORL (#13's CPU preset) and the default DASP (#17's check).
# - raw states (the presets' normalisation off) on the 1M medium data in lineage-1m-raw, 30k pretraining steps.
# A failed analysis is logged, not fatal; one whose q_quality file is there already is not run again.
set -ex
old=/tmp/grid-wt new=/tmp/grid-wt-26 raw=/tmp/grid-wt-32
git -C /work/main worktree prune
[ -d $old ] || git -C /work/main worktree add --detach $old b3ece92
[ -d $new ] || git -C /work/main worktree add --detach $new f9496a9
[ -d $raw ] || git -C /work/main worktree add --detach $raw b0b5429
# each worktree's code must be the commit named above (the results' files may differ: they are not code)
git -C $old diff --quiet b3ece92 -- sb3_dasp 'benchmarks/*.py'
git -C $new diff --quiet f9496a9 -- sb3_dasp 'benchmarks/*.py'
git -C $raw diff --quiet b0b5429 -- sb3_dasp 'benchmarks/*.py'
cd $old  # step 1 on b3ece92; edits in /work/main do not reach the workers
export MINARI_DATASETS_PATH=/work/data/minari
py=/work/main/.venv/bin/python
common=(--eval-freq 3000 --eval-episodes 5 --precision auto --workers 1 --threads 2)
run() { $py -m benchmarks.run "${common[@]}" "$@"; }
two() { run "$@" --workers 2 --threads 1; }  # two one-thread cells at a time
out=/work/main/benchmarks/results
medium=(--datasets bench1m/hopper/medium-v0 --pretrain-steps 30000 --out $out/lineage-1m-dasp)
me=(--datasets bench1m/hopper/medium-expert-v0 --pretrain-steps 30000 --out $out/lineage-1m-me)
base=(--datasets bench1m/hopper/medium-v0 --pretrain-steps 3000 --out $out/lineage-1m-stop15)
k20=(--datasets bench1m/hopper/medium-v0 --out $out/lineage-1m-k20)
rawstates=(--datasets bench1m/hopper/medium-v0 --pretrain-steps 30000 --out $out/lineage-1m-raw)
decision=(dasp-a1-k2-res dasp-k2-authors)
# the medium data must be the data the stopped cells trained on (its digest on stop 25's rebuild, 2,608 episodes)
$py -m benchmarks.data_digest bench1m/hopper/medium-v0 --out $out/data_digest.jsonl \
  --expect 9d1c25c665feb1f0dadb352d3fee1029455e6f9aadfc329d4812c0bfe13c0394
analyse() {  # analyse FOLDER TAG CONFIG...: q_quality, OOS at steps 500 and 200, term_scale, on the kept models
  local folder=$1 tag=$2 dataset
  shift 2
  if [ -e "$folder/q_quality-$tag.md" ]; then  # an earlier session analysed these cells: not again
    echo "analyse: $folder $tag was done already"
    return
  fi
  dataset=$($py -c "import json, pathlib, sys; print(json.loads(next(pathlib.Path(sys.argv[1]).rglob('result.json'))\
.read_text())['dataset'])" "$folder")
  $py -m benchmarks.q_quality "$folder" --configs "$@" --episodes 5 --overwrite --out "$folder/q_quality-$tag.md" \
    || echo "analyse: q_quality failed"
  for step in 500 200; do
    $py -m benchmarks.oos_eval "$folder" --start-step $step --episodes 10 --configs "$@" --tag "$tag" --overwrite \
      || echo "analyse: oos_eval at step $step failed"
  done
  local zips=() config cell
  for config in "$@"; do
    for cell in "$folder"/cells/*/"$config"/seed*; do
      if [[ $config == dasp* && -e $cell/result.json && -e $cell/last_model.zip ]]; then
        zips+=("$cell/last_model.zip")
      fi
    done
  done
  if [ ${#zips[@]} -gt 0 ]; then  # the DASP terms' weights on each DASP model (appended to results/term_scale.jsonl)
    $py -m benchmarks.term_scale --dataset "$dataset" --models "${zips[@]}" || echo "analyse: term_scale failed"
  fi
}
at_step() {  # at_step FOLDER... --step N --out FILE: every cell of the folders at one step
  $py -m benchmarks.at_step "$@" --configs "${decision[@]}" dasp-k2-res dasp-k2 rorl-k2 sacn-norm --overwrite \
    || echo "at_step failed"
}
# 1. #17's decision cells on Hopper medium at 30k steps: the residual model at alpha 1, the authors' model
run --budget 30000 --configs dasp-a1-k2-res --seeds 1 2 "${medium[@]}"
run --budget 30000 --configs dasp-k2-authors --seeds 0 1 2 "${medium[@]}"
run --budget 30000 --configs dasp-a1-k2-res --seeds 0 "${medium[@]}"  # again: its model was lost
$py - $out/lineage-1m-dasp-a1-seed0-stop21/cells/bench1m__hopper__medium-v0/dasp-a1-k2-res/seed0 \
  $out/lineage-1m-dasp/cells/bench1m__hopper__medium-v0/dasp-a1-k2-res/seed0 \
  > $out/lineage-1m-dasp/seed0-rerun-check.txt <<'EOF' || echo "rerun check failed"
import sys
import numpy as np
first, again = (np.load(f"{folder}/evaluations.npz") for folder in sys.argv[1:])
n = len(again["timesteps"])
print(f"dasp-a1-k2-res seed 0, trained again (stop 23) against its first run (stops 20-21), {n} evaluations:")
for key in ("timesteps", "results", "ep_lengths", "normalized_results"):
    print(f"{key}: identical {np.array_equal(first[key][:n], again[key])}")
print("first run, normalised score:", np.round(first["normalized_results"][:n].mean(1), 1).tolist())
print("again, normalised score:    ", np.round(again["normalized_results"].mean(1), 1).tolist())
EOF
at_step $out/lineage-1m-dasp $out/lineage-1m-stop15 --step 30000 --out $out/lineage-1m-dasp/at_step-30k.md
analyse $out/lineage-1m-dasp 30k "${decision[@]}"
cd $new  # the cells that start from here on f9496a9
# 2. the same on Hopper medium-expert, with RORL beside them
[ -e /work/data/minari/bench1m/hopper/medium-expert-v0 ] || bash $out/build_me1m-stop17.sh
$py -m benchmarks.data_digest bench1m/hopper/medium-expert-v0 --out $out/data_digest.jsonl \
  --expect 67cf4a475357d8e375acb409f1134449b95cfe879dbd23fb37dd7e716fbddc78
run --budget 30000 --configs dasp-a1-k2-res dasp-k2-authors rorl-k2 --seeds 0 "${me[@]}"
two --budget 30000 --configs dasp-a1-k2-res dasp-k2-authors --seeds 1 2 "${me[@]}"
at_step $out/lineage-1m-me --step 30000 --out $out/lineage-1m-me/at_step-30k.md
analyse $out/lineage-1m-me 30k "${decision[@]}" rorl-k2
# 3. SAC-N's seeds 1-2 at 60k (#13's three-seed q_quality: seed 0's model was lost, its figure stands)
run --budget 60000 --configs sacn-norm --seeds 1 2 "${base[@]}"
[ -e $out/lineage-1m-stop15/q_quality-60k-sacn.md ] || $py -m benchmarks.q_quality $out/lineage-1m-stop15 \
  --configs sacn-norm --episodes 5 --overwrite --out $out/lineage-1m-stop15/q_quality-60k-sacn.md \
  || echo "q_quality failed"
# 3b. #17's raw-state check: the two DASP models with the presets' normalisation off, as the DASP README's command
cd $raw
two --budget 30000 --configs dasp-a1-k2-res-raw dasp-k2-authors-raw --seeds 0 "${rawstates[@]}"
cd $new
# 4. #13's K = 20 run, for the CPU preset (about 8 hours here on f9496a9, 0.9-1.1 steps/s before evaluations)
run --budget 30000 --configs rorl-k20 --seeds 0 "${k20[@]}"
# 4b. #17's K = 20 check of the default DASP (the paper's model pretrained 30k steps, residual, alpha 1)
run --budget 30000 --configs dasp-a1-k20-res --seeds 0 --pretrain-steps 30000 "${k20[@]}"
# 5. the decision cells on to 60k steps, then their analysis at 60k
cd $old  # the medium cells go on on the code they started on
run --budget 60000 --configs "${decision[@]}" --seeds 0 1 2 "${medium[@]}" --extend
analyse $out/lineage-1m-dasp 60k-stop23 "${decision[@]}"
cd $new
run --budget 60000 --configs "${decision[@]}" --seeds 0 "${me[@]}" --extend
two --budget 60000 --configs "${decision[@]}" --seeds 1 2 "${me[@]}" --extend
analyse $out/lineage-1m-me 60k "${decision[@]}"
