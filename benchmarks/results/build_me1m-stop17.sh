#!/usr/bin/env bash
# Stop 17: the 1M-transition expert data and the 2M medium-expert data that #17's grid needs beside
# bench1m/hopper/medium-v0 (stop 15), as D4RL builds medium-expert: the medium and the expert data concatenated.
# The expert is the 400k-step SAC checkpoint of shared/behavior, as in bench100k (stop 12) and the validity study.
set -ex
cd /work/main
export MINARI_DATASETS_PATH=/work/data/minari
py=/work/main/.venv/bin/python
$py -m sb3_dasp.datasets collect Hopper-v5 --policy ../shared/behavior/hopper-v5-400000.zip \
  --dataset-id bench1m/hopper/expert-v0 --size 1000000 --seed 2 --threads 1
$py -m sb3_dasp.datasets combine bench1m/hopper/medium-v0 bench1m/hopper/expert-v0 \
  --dataset-id bench1m/hopper/medium-expert-v0 --threads 1
