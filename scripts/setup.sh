#!/usr/bin/env bash
# Idempotent set-up of a fresh machine for running the daemon: the Debian package it
# needs, then a virtual environment in .venv with the project and its development tools.
# The tests' own Debian packages (the dashboard test's browser) are scripts/test-setup.sh's.
set -euo pipefail
cd "$(dirname "$0")/.."

# pyrealsense2 loads libusb-1.0 even for its software device
if ! ldconfig -p | grep -q 'libusb-1.0.so.0'; then
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        libusb-1.0-0
fi

stamp=.venv/.installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    [ -x .venv/bin/python ] || python3 -m venv .venv
    # The CPU build, pinned first: an unpinned torch would resolve a multi-GB CUDA build.
    .venv/bin/python -m pip install -q "torch==2.13.0"
    .venv/bin/python -m pip install -q -e ".[dev]"
    touch "$stamp"
fi
