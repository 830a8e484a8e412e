#!/usr/bin/env bash
# Trains the embedded default model the way the shipped one was trained, on two CPU cores:
#   1. stage 1 (base G), two runs: 3000 steps from random weights, then 3600 steps from those weights
#      with the mapping's learning rate raised (BaseTrainConfig.mapping_lr_scale);
#   2. stage 2 (NeRFFaceEditing) and its no-L_Sim ablation side by side, one core each, same steps;
#   3. ships the pair (scripts/ship_default_model.sh: copies, `nfe eval`, the figure) and measures the ablation.
# Each stage stops cleanly at its --max-minutes and resumes where it stopped when run again.
#   scripts/train_default_model.sh [OUT_DIR]        (default out/)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-out}
nfe=.venv/bin/nfe
$nfe weights fetch
$nfe train base --preset tiny --steps 3000 --batch 4 --max-minutes 70 --cache "$out/base_data" --out "$out/train_base"
$nfe train base --preset tiny --steps 3600 --batch 4 --init "$out/train_base/base.safetensors" --max-minutes 100 \
    --cache "$out/base_data" --out "$out/train_base2"
base="$out/train_base2/base.safetensors"
OMP_NUM_THREADS=1 $nfe train nfe --base "$base" --steps 1200 --max-minutes 50 --out "$out/train_nfe2" &
OMP_NUM_THREADS=1 $nfe train nfe --base "$base" --steps 1200 --max-minutes 50 --ablation no-sim --out "$out/train_nfe2_nosim" &
wait
scripts/ship_default_model.sh "$base" "$out/train_nfe2/nfe.safetensors"
$nfe eval --model "$out/train_nfe2_nosim/nfe.safetensors" --base "$base" --json --out docs/model_eval_no_sim.json > /dev/null
