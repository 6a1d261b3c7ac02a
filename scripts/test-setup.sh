#!/usr/bin/env bash
# Idempotent set-up of what only the tests need, after scripts/setup.sh: the dashboard's
# test drives Debian's Chromium (Playwright never downloads a browser of its own here).
set -euo pipefail
cd "$(dirname "$0")/.."

# CHROMIUM: where it is looked for (the tests of this script point it elsewhere)
if [ ! -x "${CHROMIUM:-/usr/bin/chromium}" ]; then
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium
fi
