#!/usr/bin/env bash
# The main job: set up, then train the paper's CNN policy to catch a stream of liquid with analytic policy
# gradients through the differentiable simulation (a few minutes on 2 CPU cores).
# Writes runs/catching_apg_demo/{learning_curve.png, metrics.csv, catching_paper.{md,json,png,mp4}, ...}.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh test
# --force: a rerun replaces the previous demo run (a plain run refuses a folder that holds files).
.venv/bin/python train.py train apg --config configs/train/catching_apg_demo.yaml --out runs/catching_apg_demo --force "$@"
