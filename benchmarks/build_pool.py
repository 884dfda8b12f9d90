"""Build outcome pools: run an agent once on each of N initial conditions from P_X, store (x, seed, C, return, length).

One command per domain builds (or resumes) the pools of all its agents, cheapest first::

    nohup env PRIORITY_JOB=1 python benchmarks/build_pool.py --domain cartpole --part 0/2 &
    nohup env PRIORITY_JOB=1 python benchmarks/build_pool.py --domain cartpole --part 1/2 &

The builder is :mod:`harness.pool_builder` (``--help`` lists its options; its docstring says how
blocks, parts, resuming and verification work).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness.outcome_pool import refused_in_one_line
from harness.pool_builder import main

if __name__ == "__main__":
    raise SystemExit(refused_in_one_line(main))
