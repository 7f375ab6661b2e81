#!/usr/bin/env bash
# Create .venv and install spnets-gym into it (idempotent; reinstalls when pyproject.toml changes).
# Usage: scripts/setup.sh [extra ...]   e.g. scripts/setup.sh test bench
set -euo pipefail
cd "$(dirname "$0")/.."
python_bin="${PYTHON:-python3}"
extras="${*:-test}"
extras="${extras// /,}"
if [ ! -x .venv/bin/python ]; then
  "$python_bin" -m venv .venv
fi
# The stamp covers what decides the install: pyproject.toml, this script and the extras.
stamp=".venv/.spnets-gym-$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -c1-16)-${extras//,/-}"
root="$(pwd)"
# Import from another folder, so the check sees the installed package, not ./spnets_gym.
if [ ! -f "$stamp" ] || ! (cd / && "$root/.venv/bin/python" -c "import spnets_gym.physics" 2>/dev/null); then
  rm -f .venv/.spnets-gym-*
  .venv/bin/python -m pip install --quiet --disable-pip-version-check --upgrade pip
  # The CPU wheel of torch 2.13.0 is what this machine provides; any other spec pulls a multi-GB CUDA build.
  .venv/bin/python -m pip install --quiet --disable-pip-version-check "torch==2.13.0"
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -e ".[${extras}]"
  touch "$stamp"
fi
