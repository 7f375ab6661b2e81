#!/usr/bin/env bash
# Set up, then run the test suite (fast, CPU). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh test
# On a fresh clone, or after a kernel module changed, compile the kernels ahead, in parallel processes
# (python -m spnets_gym.warmup --float64, one process a core), where the tests would compile them one after another.
# The stamp names the kernel modules' contents; a failure only means that the tests compile the kernels themselves.
stamp=".venv/.kernels-$(cat spnets_gym/physics/*_numba.py spnets_gym/_camera_kernels_numba.py | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ]; then
  echo "scripts/test.sh: compiling the CPU kernels ahead (python -m spnets_gym.warmup --float64; log: .venv/warmup.log)"
  began=$SECONDS
  if .venv/bin/python -m spnets_gym.warmup --float64 > .venv/warmup.log 2>&1; then
    rm -f .venv/.kernels-*
    touch "$stamp"
    echo "scripts/test.sh: $(tail -n 1 .venv/warmup.log) [$((SECONDS - began)) s]"
  else
    echo "scripts/test.sh: the warm-up failed (.venv/warmup.log); the tests compile the kernels themselves" >&2
  fi
fi
exec .venv/bin/python -m pytest "$@"
