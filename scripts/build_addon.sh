#!/usr/bin/env bash
# Builds dist/nerf_face_editing-<version>.zip with Blender's own extension builder (shipped in the bpy
# wheel), after validating the manifest. The label table is copied from the engine (one definition).
set -euo pipefail
cd "$(dirname "$0")/.."
ext=$(ls -d .venv/lib/python3.11/site-packages/bpy/*/scripts/addons_core/bl_pkg/cli/blender_ext.py | head -1)
stage=$(mktemp -d)
trap 'rm -rf "$stage"' EXIT
cp addon/*.py addon/blender_manifest.toml "$stage/"
cp nfe_engine/labels.py "$stage/labels.py"
mkdir -p dist
.venv/bin/python "$ext" validate "$stage"
.venv/bin/python "$ext" build --source-dir "$stage" --output-dir dist
ls dist/nerf_face_editing-*.zip
