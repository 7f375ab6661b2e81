#!/usr/bin/env bash
# Set up with the optional peer (Taichi), then run the step-time benchmark. Extra arguments go to it.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh test bench
exec .venv/bin/python benchmarks/step_time.py "$@"
