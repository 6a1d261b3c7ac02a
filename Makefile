# Two entry points, each doing all set-up first (see README).
.PHONY: setup serve test lint

setup:
	@scripts/setup.sh

serve: setup
	.venv/bin/grainctl serve

lint: setup
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .
	.venv/bin/mypy

test: lint
	.venv/bin/python -m pytest -q
