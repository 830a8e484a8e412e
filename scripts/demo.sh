#!/usr/bin/env bash
# The demo: generate a face and render it from three views with labels and depth, into out/demo/.
# Uses the embedded default model when this build has it, otherwise the `tiny` preset's untrained
# initial weights (the pipeline runs end to end; the pictures are not faces until the model is trained).
set -euo pipefail
cd "$(dirname "$0")/.."
nfe=.venv/bin/nfe
model=default
if ! .venv/bin/python -c "from nfe_engine.engine import EMBEDDED_MODEL; raise SystemExit(not EMBEDDED_MODEL.is_file())"; then
    model=init:tiny
    echo "demo: the embedded default model is not in this build yet; using --model init:tiny (untrained weights)"
fi
out=out/demo
mkdir -p "$out"
$nfe generate --model "$model" --seed 7 --truncation 0.7 --out "$out/face.nfe"
for yaw in -30 0 30; do
    $nfe render "$out/face.nfe" --model "$model" --yaw "$yaw" --pitch 5 --size 256 \
        --out "$out/rgb_yaw${yaw}.png" --labels "$out/labels_yaw${yaw}.png" --depth "$out/depth_yaw${yaw}.exr" --json
done
echo "demo: wrote $(ls "$out" | wc -l) files to $out/"
