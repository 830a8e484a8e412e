#!/usr/bin/env bash
# The demo: the engine from the command line (a face rendered from three views with labels and depth),
# then the main job in Blender's Python (the bpy module): generate, edit with a prepared mask, transfer a
# style, import both meshes with textures, save out/demo/demo.blend and render out/demo/demo.png.
set -euo pipefail
cd "$(dirname "$0")/.."
nfe=.venv/bin/nfe
out=out/demo
mkdir -p "$out"
$nfe generate --seed 7 --truncation 0.7 --out "$out/face.nfe"
for yaw in -30 0 30; do
    $nfe render "$out/face.nfe" --yaw "$yaw" --pitch 5 --size 256 \
        --out "$out/rgb_yaw${yaw}.png" --labels "$out/labels_yaw${yaw}.png" --depth "$out/depth_yaw${yaw}.exr" --json
done
./scripts/build_addon.sh > /dev/null
rm -f "$out/demo.blend"
BLENDER_USER_RESOURCES="$PWD/out/blender_user" .venv/bin/python scripts/demo_blender.py dist/nerf_face_editing-0.1.0.zip "$out" | tail -1
echo "demo: wrote $(ls "$out" | wc -l) files to $out/ (demo.blend, demo.png: open them)"
