"""Wall-clock of an evaluation's phases, before and after the direct, batched policy path, in alternating rounds.

* ``continuation``: the continuation phase on stock ``highway-fast-v0`` (the committed highway-env DQN,
  ``continuation_dataset`` with ``--episodes`` episodes, 1 worker): *before* runs the policy through
  ``model.predict`` one episode at a time (``load_policy(path, direct=False)``, which is the engine's
  path before the direct forward pass), *after* as users get it; the seconds per 1,000 episodes are
  extrapolated from the measured seconds per episode.
* ``main``: the main job, ``advgym-evaluate --policy <copy of examples/agents/cartpole>/model.zip
  --episodes N --workers 1 --no-video --no-progress``, *after* with this checkout's command and
  *before* with the code of ``--before``, a checkout of the commit before the change (with a venv in
  ``.venv`` where advgym is installed), e.g. ``git worktree add --detach /tmp/before c4eab4f``.

    PYTHONPATH=. python benchmarks/bench_phases.py --before /tmp/before --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import advgym  # noqa: F401  (registers the ids)
from advgym.data.continuation import continuation_dataset
from advgym.engine.envs import EnvSpec
from advgym.engine.policies import load_policy

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
DQN = REPO / "examples/agents/highway_fast_dqn_s0/model.zip"
CARTPOLE = REPO / "examples/agents/cartpole"


def continuation_seconds(policy: Any, episodes: int, seed: int, directory: Path) -> float:
    start = time.perf_counter()
    continuation_dataset(policy, EnvSpec(env_id="highway-fast-v0"), directory, episodes=episodes, seed=seed,
                         workers=1, progress=False)  # fmt: skip
    return time.perf_counter() - start


def main_job_seconds(checkout: Path, episodes: int, directory: Path) -> float:
    """Seconds of one main job by ``checkout``'s code (its ``.venv`` if it has one), on a fresh copy of the agent."""
    venv = checkout / ".venv" / "bin" / "python"
    python = str(venv) if venv.exists() else sys.executable
    agent = directory / "agent"
    shutil.copytree(CARTPOLE, agent)  # a fresh copy: no AVF cache, nothing written into the repo
    command = [python, "-m", "advgym.cli", "--policy", str(agent / "model.zip"), "--episodes", str(episodes),
               "--workers", "1", "--no-video", "--no-progress", "--out", str(directory / "out")]  # fmt: skip
    start = time.perf_counter()
    env = {**os.environ, "PYTHONPATH": str(checkout)}  # that checkout's advgym, whatever else is installed
    subprocess.run(command, check=True, capture_output=True, cwd=directory, env=env)
    seconds = time.perf_counter() - start
    report = json.loads((directory / "out" / "report.json").read_text())
    assert report["timings"]["total_s"] <= seconds
    return seconds


def _summary(before: list[float], after: list[float]) -> dict[str, Any]:
    ratio = np.array(before) / np.array(after)
    return {"before_s": before, "after_s": after, "speedup": [float(r) for r in ratio],
            "speedup_median": float(np.median(ratio))}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=8, help="continuation episodes per run")
    parser.add_argument("--main-episodes", type=int, default=100, help="--episodes of the main job")
    parser.add_argument("--before", type=Path, default=None, help="checkout of the code before (none: no main job)")
    parser.add_argument("--out", type=Path, default=RESULTS / "phases.json")
    args = parser.parse_args()
    load_before = os.getloadavg()
    rows: dict[str, Any] = {}
    before_c, after_c, before_m, after_m = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for label, policy, out in (("before", load_policy(DQN, direct=False), before_c), ("after", DQN, after_c)):
                out.append(continuation_seconds(policy, args.episodes, r, Path(tmp) / f"c{r}{label}"))
            if args.before:
                for label, checkout, out in (("before", args.before, before_m), ("after", REPO, after_m)):
                    out.append(main_job_seconds(checkout, args.main_episodes, Path(tmp) / f"m{r}{label}"))
            main_job = f"; main job {before_m[-1]:.1f} s -> {after_m[-1]:.1f} s" if before_m else ""
            print(f"round {r + 1}: continuation {before_c[-1]:.1f} s -> {after_c[-1]:.1f} s{main_job}", flush=True)
    rows["continuation"] = {**_summary(before_c, after_c), "episodes": args.episodes,
                            "s_per_1000_before": float(np.median(before_c)) / args.episodes * 1000,
                            "s_per_1000_after": float(np.median(after_c)) / args.episodes * 1000}  # fmt: skip
    if before_m:
        rows["main"] = {**_summary(before_m, after_m), "episodes": args.main_episodes}
    args.out.write_text(json.dumps({"load_before": load_before, "load_after": os.getloadavg(), **rows}, indent=2))
    print(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
