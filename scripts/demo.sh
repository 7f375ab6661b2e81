#!/usr/bin/env bash
# The main job: set up, then simulate a block of liquid falling into a box.
# Writes runs/falling_block/{final.png,first.png,falling_block.mp4,metrics.csv,summary.json}.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh test
.venv/bin/python train.py simulate --config configs/simulate/falling_block.yaml --out runs/falling_block "$@"
