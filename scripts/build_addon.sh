#!/usr/bin/env bash
# Builds dist/nerf_face_editing-<version>.zip with Blender's own extension builder (shipped in the bpy
# wheel) from the top-level blender_manifest.toml and addon/, after validating them. The label table and the
# conventions both sides share (face file names, orbit camera, worker protocol) are copied from the engine.
set -euo pipefail
cd "$(dirname "$0")/.."
ext=$(ls -d .venv/lib/python3.11/site-packages/bpy/*/scripts/addons_core/bl_pkg/cli/blender_ext.py | head -1)
stage=$(mktemp -d)
trap 'rm -rf "$stage"' EXIT
cp addon/*.py blender_manifest.toml "$stage/"
cp nfe_engine/labels.py nfe_engine/conventions.py "$stage/"
mkdir -p dist
.venv/bin/python "$ext" validate "$stage"
.venv/bin/python "$ext" build --source-dir "$stage" --output-dir dist
ls dist/nerf_face_editing-*.zip
