#!/usr/bin/env bash
# Trains the embedded default model the way the shipped one was trained, on two CPU cores:
#   1. stage 1 (base G), three runs: 3000 steps from random weights with EG3D's mapping rate; 1200 steps
#      of a 3600-step schedule from those weights with the mapping's rate raised 100x (the shipped run
#      also raised the camera embedding's, a bug since fixed, so this one differs there); 1700 steps
#      from those weights (the shipped run stopped at its --max-minutes);
#   2. stage 2 (NeRFFaceEditing) and its no-L_Sim ablation side by side, one core each, same steps,
#      then stage 2 alone for 1200 more steps (and the ablation measured);
#   3. stage 1, run 4 (a fresh lr-1e-3 schedule from run 3), stage 2 runs 3, 4 and 5 on it, each from the last's weights;
#   3b. stage 1, run 5 (bf16, torchrun on two processes) and stage 2 run 6 on it, from run 5's weights;
#   3c. stage 2 run 7; the teacher (Theta adapted to base run 5's images); stage 2 runs 8 and 9, taught by it;
#   4. ships the pair and the teacher (scripts/ship_default_model.sh: copies, `nfe eval`, every figure).
# Each run stops cleanly at its --max-minutes and resumes where it stopped when run again.
#   scripts/train_default_model.sh [OUT_DIR]        (default out/)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-out}
nfe=.venv/bin/nfe
$nfe weights fetch
$nfe train base --preset tiny --steps 3000 --batch 4 --mapping-lr-scale 1 --max-minutes 70 --cache "$out/base_data" --out "$out/train_base"
$nfe train base --preset tiny --steps 3600 --until 1200 --batch 4 --init "$out/train_base/base.safetensors" \
    --cache "$out/base_data" --out "$out/train_base2"
$nfe train base --preset tiny --steps 1700 --batch 4 --init "$out/train_base2/base.safetensors" --max-minutes 40 \
    --cache "$out/base_data" --out "$out/train_base3"
base="$out/train_base3/base.safetensors"
OMP_NUM_THREADS=1 $nfe train nfe --base "$base" --steps 800 --max-minutes 46 --out "$out/train_nfe2" &
OMP_NUM_THREADS=1 $nfe train nfe --base "$base" --steps 800 --max-minutes 46 --ablation no-sim --out "$out/train_nfe2_nosim" &
wait
# stage 2, run 2: 1200 more steps from run 1's weights
OMP_NUM_THREADS=1 $nfe train nfe --base "$base" --init "$out/train_nfe2/nfe.safetensors" --steps 1200 --max-minutes 66 --out "$out/train_nfe3"
$nfe eval --model "$out/train_nfe2_nosim/nfe.safetensors" --base "$base" --json --out docs/model_eval_no_sim.json > /dev/null
# stage 1, run 4: a fresh schedule from run 3's weights (the shipped run stopped at its --max-minutes, 2866 steps)
OMP_NUM_THREADS=1 $nfe train base --preset tiny --steps 3000 --lr 1e-3 --batch 4 --init "$base" --max-minutes 100 \
    --cache "$out/base_data" --out "$out/train_base4"
base="$out/train_base4/base.safetensors"
# stage 2, run 3: from run 2's weights on the new base (stopped at its --max-minutes, 1182 steps)
OMP_NUM_THREADS=1 $nfe train nfe --base "$base" --init "$out/train_nfe3/nfe.safetensors" --steps 1200 --max-minutes 70 --out "$out/train_nfe4"
# stage 2, run 4: a fresh schedule from run 3's weights, taught by the retrained Theta (the shipped run: 1200 steps in two
# sittings, 55 + 30 min; the second was the same command again, which resumes from the checkpoint)
OMP_NUM_THREADS=1 $nfe train nfe --base "$base" --init "$out/train_nfe4/nfe.safetensors" --steps 1200 --out "$out/train_nfe5"
# stage 2, run 5: a fresh schedule from run 4's weights under bf16 autocast, two processes (torchrun, gloo, one core
# each: twice the samples a step). The shipped run's first 450 steps ran in one process (150 in fp32, then bf16; the
# schedule then spanned 1800 steps), the rest as here.
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train nfe \
    --base "$base" --init "$out/train_nfe5/nfe.safetensors" --steps 1400 --out "$out/train_nfe6"
# stage 1, run 5: a fresh schedule from run 4's weights, bf16, two processes (the views rendered first, two at a time)
.venv/bin/python -m nfe_engine.training.base_data 1000000 2000 4 128 "$out/base_data"
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train base \
    --preset tiny --init "$base" --steps 2400 --lr 1e-3 --batch 4 --max-minutes 75 --cache "$out/base_data" --out "$out/train_base5"
base="$out/train_base5/base.safetensors"
# stage 2, run 6: a fresh schedule from run 5's weights on the new base, two processes
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train nfe \
    --base "$base" --init "$out/train_nfe6/nfe.safetensors" --steps 600 --max-minutes 36 --out "$out/train_nfe7"
# stage 2, run 7: a fresh schedule from run 6's weights (stopped at its --max-minutes, 1,094 steps, in two sittings: the
# second was the same command again)
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train nfe \
    --base "$base" --init "$out/train_nfe7/nfe.safetensors" --steps 1200 --max-minutes 70 --out "$out/train_nfe8"
# the teacher: the shipped parser fine-tuned on 500 world renders and the base's images of its first 1,000 training heads
# (the world's views of those heads are read from out/base_data, rendered there where missing)
OMP_NUM_THREADS=1 $nfe train parser --views 500 --held-out 200 --size 256 --steps 500 --lr 5e-4 \
    --init nfe_engine/models/parser.safetensors --base "$base" --heads 1000 --out "$out/teacher.safetensors"
# stage 2, run 8: a fresh schedule from run 7's weights, taught by that teacher
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train nfe \
    --base "$base" --init "$out/train_nfe8/nfe.safetensors" --parser "$out/teacher.safetensors" --steps 1100 --max-minutes 62 \
    --out "$out/train_nfe9"
# stage 2, run 9: a fresh schedule from run 8's weights, the same teacher (the shipped run: 1,200 steps in two sittings)
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train nfe \
    --base "$base" --init "$out/train_nfe9/nfe.safetensors" --parser "$out/teacher.safetensors" --steps 1200 \
    --out "$out/train_nfe10"
# teacher v2: all 4,000 world renders and the base's images of all 2,000 training heads, from the first teacher
OMP_NUM_THREADS=2 $nfe train parser --views 4000 --held-out 200 --size 256 --steps 1000 --lr 5e-4 \
    --init "$out/teacher.safetensors" --base "$base" --heads 2000 --out "$out/teacher2.safetensors"
# stage 2, run 10: a fresh schedule from run 9's weights, taught by teacher v2
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train nfe \
    --base "$base" --init "$out/train_nfe10/nfe.safetensors" --parser "$out/teacher2.safetensors" --steps 1100 \
    --out "$out/train_nfe11"
# stage 2, run 11: a fresh schedule from run 10's weights, the same teacher
OMP_NUM_THREADS=1 .venv/bin/python -m torch.distributed.run --standalone --nproc-per-node 2 -m nfe_engine train nfe \
    --base "$base" --init "$out/train_nfe11/nfe.safetensors" --parser "$out/teacher2.safetensors" --steps 1100 \
    --out "$out/train_nfe12"
scripts/ship_default_model.sh "$base" "$out/train_nfe12/nfe.safetensors" "$out/teacher2.safetensors"
