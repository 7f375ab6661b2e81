"""``python -m spnets_gym <command> ...``: the same as ``python train.py <command> ...`` (:mod:`spnets_gym.cli`)."""

import sys

from spnets_gym.cli import main

sys.exit(main())
