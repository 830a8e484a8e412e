# Entry points. Each sets up .venv itself (scripts/setup_env.sh) on a fresh machine.
.PHONY: demo test test-blender bench setup addon

setup:
	./scripts/setup_env.sh

demo: setup
	./scripts/demo.sh

test: setup
	.venv/bin/python -m pytest tests

# the add-on's headless tests on Blender 5.0 (bpy 5.0.1, in .venv-blender5); `make test` runs them on 4.5 LTS
test-blender:
	./scripts/test_blender.sh

bench: setup
	.venv/bin/nfe bench render --preset tiny --json
	.venv/bin/nfe bench render --preset ffhq512 --json

addon: setup
	./scripts/build_addon.sh
