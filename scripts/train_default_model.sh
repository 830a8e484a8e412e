#!/usr/bin/env bash
# Trains the embedded default model on two CPU cores, the way the shipped one was trained:
#   1. the base generator (stage 1): a schedule from random weights, then three more, each from the last's weights;
#   2. the NeRFFaceEditing stage (stage 2) on that base, each schedule from the last's weights, and its no-L_Sim
#      ablation; from the fourth on, two processes (torchrun, gloo, one core each) under bf16;
#   3. the teacher: the shipped face parser adapted to the base's images, then stage 2 taught by it;
#   4. ships the pair and the teacher (scripts/ship_default_model.sh: copies, `nfe eval`, every figure).
# Each step stops cleanly at its --max-minutes and resumes where it stopped when run again.
#   scripts/train_default_model.sh [OUT_DIR]        (default out/)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-out}
nfe=.venv/bin/nfe
$nfe weights fetch lpips_vgg16 inception_v3
$nfe train base --preset tiny --steps 3000 --batch 4 --mapping-lr-scale 1 --max-minutes 70 --cache "$out/base_data" --out "$out/train_base"
$nfe train base --preset tiny --steps 3600 --until 1200 --batch 4 --init "$out/train_base/base.safetensors" \
    --cache "$out/base_data" --out "$out/train_base2"
$nfe train base --preset tiny --steps 1700 --batch 4 --init "$out/train_base2/base.safetensors" --max-minutes 40 \
    --cache "$out/base_data" --out "$out/train_base3"
base="$out/train_base3/base.safetensors"
OMP_NUM_THREADS=1 $nfe train nfe --base "$base" --steps 800 --max-minutes 46 --out "$out/train_nfe2" &
OMP_NUM_THREADS=1 $nfe train nfe --base "$base" --steps 800 --max-minutes 46 --ablation no-sim --out "$out/train_nfe2_nosim" &
wait
OMP_NUM_THREADS=1 $nfe train nfe --base "$base" --init "$out/train_nfe2/nfe.safetensors" --steps 1200 --max-minutes 66 --out "$out/train_nfe3"
$nfe eval --model "$out/train_nfe2_nosim/nfe.safetensors" --base "$base" --json --out "$out/model_eval_no_sim.json" > /dev/null
OMP_NUM_THREADS=1 $nfe train base --preset tiny --steps 3000 --lr 1e-3 --batch 4 --init "$base" --max-minutes 100 \
    --cache "$out/base_data" --out "$out/train_base4"
base="$out/train_base4/base.safetensors"
OMP_NUM_THREADS=1 $nfe train nfe --base "$base" --init "$out/train_nfe3/nfe.safetensors" --steps 1200 --max-minutes 70 --out "$out/train_nfe4"
OMP_NUM_THREADS=1 $nfe train nfe --base "$base" --init "$out/train_nfe4/nfe.safetensors" --steps 1200 --out "$out/train_nfe5"
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train nfe \
    --base "$base" --init "$out/train_nfe5/nfe.safetensors" --steps 1400 --out "$out/train_nfe6"
.venv/bin/python -m nfe_engine.training.view_sets 1000000 2000 4 128 "$out/base_data"
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train base \
    --preset tiny --init "$base" --steps 2400 --lr 1e-3 --batch 4 --max-minutes 75 --cache "$out/base_data" --out "$out/train_base5"
base="$out/train_base5/base.safetensors"
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train nfe \
    --base "$base" --init "$out/train_nfe6/nfe.safetensors" --steps 600 --max-minutes 36 --out "$out/train_nfe7"
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train nfe \
    --base "$base" --init "$out/train_nfe7/nfe.safetensors" --steps 1200 --max-minutes 70 --out "$out/train_nfe8"
OMP_NUM_THREADS=1 $nfe train parser --views 500 --held-out 200 --size 256 --steps 500 --lr 5e-4 \
    --init nfe_engine/weights/parser.safetensors --base "$base" --heads 1000 --out "$out/teacher.safetensors"
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train nfe \
    --base "$base" --init "$out/train_nfe8/nfe.safetensors" --parser "$out/teacher.safetensors" --steps 1100 --max-minutes 62 \
    --out "$out/train_nfe9"
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train nfe \
    --base "$base" --init "$out/train_nfe9/nfe.safetensors" --parser "$out/teacher.safetensors" --steps 1200 \
    --out "$out/train_nfe10"
OMP_NUM_THREADS=2 $nfe train parser --views 4000 --held-out 200 --size 256 --steps 1000 --lr 5e-4 \
    --init "$out/teacher.safetensors" --base "$base" --heads 2000 --out "$out/teacher2.safetensors"
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train nfe \
    --base "$base" --init "$out/train_nfe10/nfe.safetensors" --parser "$out/teacher2.safetensors" --steps 1100 \
    --out "$out/train_nfe11"
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train nfe \
    --base "$base" --init "$out/train_nfe11/nfe.safetensors" --parser "$out/teacher2.safetensors" --steps 1100 \
    --out "$out/train_nfe12"
scripts/ship_default_model.sh "$base" "$out/train_nfe12/nfe.safetensors" "$out/teacher2.safetensors"
