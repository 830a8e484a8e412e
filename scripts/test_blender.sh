#!/usr/bin/env bash
# The add-on's headless tests (tests/addon) on the other Blender the manifest admits: bpy $BPY_VERSION (5.0.1)
# in an environment of its own, $VENV (.venv-blender5), made by scripts/setup_env.sh as it makes .venv (the
# engine and its test dependencies; only bpy differs). bpy 4.5 LTS runs them in .venv with `make test`.
# The zip is built with that Blender's own extension builder (scripts/build_addon.sh reads $VENV too).
set -euo pipefail
cd "$(dirname "$0")/.."
export VENV=${VENV:-.venv-blender5} BPY_VERSION=${BPY_VERSION:-5.0.1}
./scripts/setup_env.sh
"$VENV"/bin/python -c "import bpy; print('bpy', bpy.app.version_string)"
"$VENV"/bin/python -m pytest tests/addon "$@"
