#!/usr/bin/env python
"""spnets-gym command line: ``python train.py {simulate,identify,preview,evaluate,train,perceive} --help``.

The commands are the jobs of :mod:`spnets_gym.jobs` (see :mod:`spnets_gym.cli`).
"""

import sys

from spnets_gym.cli import main

if __name__ == "__main__":
    sys.exit(main())
