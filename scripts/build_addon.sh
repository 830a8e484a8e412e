#!/usr/bin/env bash
# Builds dist/nerf_face_editing-<version>.zip with Blender's own extension builder (shipped in the bpy wheel) from
# the top-level blender_manifest.toml and addon/, after validating them. The extension carries the engine as data
# in bundled_engine/ (Install Engine installs it into an environment of its own; Blender never installs it): its
# wheel (code and the default model's weights), built here; a copy of pyproject.toml (the torch pin, the no-deps
# packages, the Python it needs); and download.json, what Install Engine downloads (scripts/engine_download.py).
# The label table and the conventions both sides share (face file names, orbit camera, engine version, worker
# protocol) are copied from the engine. Reproducible: fixed timestamps and modes, so the same sources (and the
# same package index) give the same bytes.
set -euo pipefail
cd "$(dirname "$0")/.."
export SOURCE_DATE_EPOCH=315532800 TZ=UTC # 1980-01-01, the earliest time a zip holds
venv=${VENV:-.venv} # another Blender's environment builds with that Blender's builder (make test-blender)
py=$venv/bin/python
ext=$(ls -d "$venv"/lib/python3.11/site-packages/bpy/*/scripts/addons_core/bl_pkg/cli/blender_ext.py | head -1)
stage=$(mktemp -d)
trap 'rm -rf "$stage"' EXIT

version=$($py -c "import tomllib; print(tomllib.load(open('blender_manifest.toml', 'rb'))['version'])")
engine_version=$(sed -n 's/^ENGINE_VERSION = "\(.*\)"$/\1/p' nfe_engine/conventions.py)
if [ "$version" != "$engine_version" ]; then
    echo "blender_manifest.toml's version $version is not the engine's $engine_version (nfe_engine/conventions.py)" >&2
    exit 1
fi

# the engine wheel, from a copy of the sources (a stale build/ folder or a .pyc cannot slip into it)
mkdir -p "$stage/src" "$stage/ext/bundled_engine"
cp -r pyproject.toml README.md nfe_engine "$stage/src/"
find "$stage/src" \( -name __pycache__ -o -name '*.egg-info' \) -prune -exec rm -rf {} +
find "$stage/src" -name '*.pyc' -delete
$py -m pip wheel --quiet --no-deps --no-build-isolation --wheel-dir "$stage/ext/bundled_engine" "$stage/src"

cp addon/*.py blender_manifest.toml "$stage/ext/"
cp nfe_engine/labels.py nfe_engine/conventions.py "$stage/ext/"
cp pyproject.toml "$stage/ext/bundled_engine/"
$py scripts/engine_download.py "$stage/ext/bundled_engine" >"$stage/ext/bundled_engine/download.json"
find "$stage/ext" -type f -exec chmod 644 {} + -exec touch -d "@$SOURCE_DATE_EPOCH" {} +
mkdir -p dist
$py "$ext" validate "$stage/ext"
$py "$ext" build --source-dir "$stage/ext" --output-dir dist
ls dist/nerf_face_editing-"$version".zip
