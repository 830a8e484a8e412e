#!/usr/bin/env bash
# Ships a trained pair as the embedded default model, then measures it and draws its picture:
#   scripts/ship_default_model.sh out/train_base/base.safetensors out/train_nfe/nfe.safetensors
# (the training commands that make them are in docs/model-card.md).
set -euo pipefail
cd "$(dirname "$0")/.."
base=${1:-out/train_base/base.safetensors}
nfe=${2:-out/train_nfe/nfe.safetensors}
cp "$base" nfe_engine/models/default_base.safetensors
cp "$nfe" nfe_engine/models/default.safetensors
.venv/bin/nfe eval --model default --json --out docs/model_eval.json > /dev/null
.venv/bin/python scripts/make_default_model_figure.py
du -h nfe_engine/models/*.safetensors
