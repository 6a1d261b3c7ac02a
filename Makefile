# Two entry points, each doing all set-up first (see README): `make serve` sets up what
# the daemon needs, `make test` that and what only the tests need (the browser).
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
	@scripts/test-setup.sh
	.venv/bin/python -m pytest -q
