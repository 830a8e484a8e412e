# Entry points. Each sets up .venv itself (scripts/setup_env.sh) on a fresh machine.
.PHONY: demo test bench setup addon

setup:
	./scripts/setup_env.sh

demo: setup
	./scripts/demo.sh

test: setup
	.venv/bin/python -m pytest tests

bench: setup
	.venv/bin/nfe bench render --preset tiny --json
	.venv/bin/nfe bench render --preset ffhq512 --json

addon: setup
	./scripts/build_addon.sh
