"""Where a pool's episodes stop replaying: each numeric path a build can change, tried on this machine.

A pool row is (x, seed, C). Whether the same (x, seed) gives the same episode on another machine
depends on every floating-point operation the episode runs: the simulator's, the observation
normalisation's (numpy), the policy network's (torch). This script runs the same pool rows once
per *numeric path* — the defaults, torch forced to its generic kernels (``ATEN_CPU_CAPABILITY``),
numpy's SIMD dispatch switched off (``NPY_DISABLE_CPU_FEATURES``), OpenBLAS forced to another
kernel (``OPENBLAS_CORETYPE``), torch's matrix products (Intel MKL) limited to SSE4.2 or run in
MKL's reproducible mode (``MKL_CBWR``), and x moved by one part in 10^12 — each in a fresh process, and
for every step records the observation, the normalised observation and the action. Compared step
by step with the default path it says, per path, how many episodes are bit-identical, how many
change their outcome, and which stage differs first: the policy (same observation in, another
action out), the normalisation, or the simulator (same action in, another state out).

Usage:
    python benchmarks/replay_sensitivity.py --pool benchmarks/pools/humanoid/s0-final --rows 40

Writes ``benchmarks/results/replay_sensitivity_<domain>.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from advgym.common.versions import numpy_dispatch_targets

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "benchmarks" / "results"

PATHS: dict[str, dict[str, str]] = {
    "default": {},
    "torch generic kernels": {"ATEN_CPU_CAPABILITY": "default"},
    "numpy without SIMD dispatch": {"NPY_DISABLE_CPU_FEATURES": " ".join(numpy_dispatch_targets())},
    "OpenBLAS Sandybridge kernels": {"OPENBLAS_CORETYPE": "Sandybridge"},
    "MKL SSE4.2 kernels": {"MKL_ENABLE_INSTRUCTIONS": "SSE4_2"},
    "MKL reproducible mode": {"MKL_CBWR": "COMPATIBLE"},
    "x + 1e-12": {"ADVGYM_SENSITIVITY_NUDGE": "1e-12"},
}
"""Each numeric path: the environment variables set in its process."""


def record(pool_dir: Path, rows: list[int], out: Path) -> None:
    """In this process: run ``rows`` of the pool, saving every step's observation, normalised observation, action."""

    import advgym  # noqa: F401  (registers the advgym/* ids)
    from advgym.engine.policies import load_policy

    sys.path.insert(0, str(REPO / "benchmarks"))
    from harness.outcome_pool import OutcomePool, pool_env_spec, pool_policy

    pool = OutcomePool.load(pool_dir)
    meta = json.loads((pool_dir / "meta.json").read_text())
    policy = load_policy(pool_policy(pool_dir, meta))
    env = pool_env_spec(pool_dir, meta).make()
    nudge = float(os.environ.get("ADVGYM_SENSITIVITY_NUDGE", "0"))
    arrays: dict[str, np.ndarray] = {}
    for row in rows:
        x = pool.x[row].astype(np.float64)
        x = x + nudge * np.maximum(np.abs(x), 1.0) if nudge else x
        obs, _ = env.reset(seed=int(pool.seed[row]), options={"initial_condition": x})
        policy.reset(int(pool.seed[row]))
        observations, normalised, actions, failure, done = [], [], [], False, False
        while not done:
            observations.append(np.asarray(obs, dtype=np.float64))
            normalised.append(policy.obs_norm(obs) if policy.obs_norm is not None else np.asarray(obs, np.float32))
            action = policy(obs)
            actions.append(np.asarray(action, dtype=np.float64))
            obs, _, terminated, truncated, info = env.step(action)
            failure = failure or bool(info.get("failure", False))
            done = terminated or truncated
        arrays[f"{row}/obs"] = np.array(observations)
        arrays[f"{row}/norm"] = np.array(normalised)
        arrays[f"{row}/action"] = np.array(actions)
        arrays[f"{row}/failure"] = np.array(failure)
    np.savez(out, **arrays)


def _first_difference(a: np.ndarray, b: np.ndarray) -> int | None:
    """The first step at which two per-step arrays differ in any bit (or in length), else None."""
    n = min(len(a), len(b))
    differs = np.flatnonzero(np.any(a[:n] != b[:n], axis=tuple(range(1, a.ndim))))
    if len(differs):
        return int(differs[0])
    return None if len(a) == len(b) else n


def compare(reference: Any, other: Any, rows: list[int]) -> dict[str, Any]:
    """Per path: identical episodes, changed outcomes, and the first stage that differs in each diverging episode."""
    identical, changed, stages, first_steps = 0, 0, {"simulator": 0, "normalisation": 0, "policy": 0}, []
    growth = []  # the largest observation difference over the steps both episodes ran
    for row in rows:
        steps = {k: _first_difference(reference[f"{row}/{k}"], other[f"{row}/{k}"]) for k in ("obs", "norm", "action")}
        changed += bool(reference[f"{row}/failure"]) != bool(other[f"{row}/failure"])
        if all(s is None for s in steps.values()):
            identical += 1
            continue
        # Within one step the order is observation -> normalisation -> action -> next observation.
        first = min(s for s in steps.values() if s is not None)
        n = min(len(reference[f"{row}/obs"]), len(other[f"{row}/obs"]))
        growth.append(float(np.max(np.abs(reference[f"{row}/obs"][:n] - other[f"{row}/obs"][:n]))))
        first_steps.append(first)
        if steps["obs"] == first:
            stages["simulator"] += 1
        elif steps["norm"] == first:
            stages["normalisation"] += 1
        else:
            stages["policy"] += 1
    return {"episodes": len(rows), "identical": identical, "outcome_changed": changed,
            "first_stage_to_differ": stages,
            "median_first_diverging_step": float(np.median(first_steps)) if first_steps else None,
            "median_largest_obs_difference": float(np.median(growth)) if growth else 0.0}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pool", type=Path, required=True, help="an outcome pool directory")
    parser.add_argument("--rows", type=int, default=40, help="pool rows to run: its first failures, then successes")
    parser.add_argument("--record", type=Path, help=argparse.SUPPRESS)  # child process: write the steps here
    parser.add_argument("--row-list", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.record is not None:
        record(args.pool, [int(r) for r in args.row_list.split(",")], args.record)
        return 0
    sys.path.insert(0, str(REPO / "benchmarks"))
    from harness.outcome_pool import OutcomePool, pool_policy, read_meta

    pool_policy(args.pool, read_meta(args.pool))  # refused here, before a child process would unpickle it
    failure = np.load(args.pool / "failure.npy") if (args.pool / "failure.npy").is_file() else None
    if failure is None:
        failure = OutcomePool.load(args.pool).failure
    fails, oks = np.flatnonzero(failure), np.flatnonzero(~failure)
    n_fail = min(len(fails), args.rows // 2)
    rows = [int(r) for r in np.concatenate([fails[:n_fail], oks[: args.rows - n_fail]])]
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        files = {}
        for name, variables in PATHS.items():
            files[name] = Path(tmp) / f"{len(files)}.npz"
            env = {**os.environ, **variables}
            subprocess.run([sys.executable, __file__, "--pool", str(args.pool), "--record", str(files[name]),
                            "--row-list", ",".join(map(str, rows))], check=True, env=env)  # fmt: skip
        with np.load(files["default"]) as reference:
            for name in PATHS:
                with np.load(files[name]) as other:
                    results[name] = {"variables": PATHS[name], **compare(reference, other, rows)}
    from advgym.common.versions import build

    report = {"pool": str(args.pool.relative_to(REPO)) if args.pool.is_relative_to(REPO) else str(args.pool),
              "rows": rows, "build": build(), "paths": results}  # fmt: skip
    domain = args.pool.parent.name
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"replay_sensitivity_{domain}.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"{'numeric path':32s} {'identical':>10s} {'C changed':>10s}  first to differ: sim/norm/policy  "
          "median step  largest |Δobs|")  # fmt: skip
    for name, r in results.items():
        s = r["first_stage_to_differ"]
        step = "-" if r["median_first_diverging_step"] is None else f"{r['median_first_diverging_step']:.0f}"
        print(f"{name:32s} {r['identical']:>4d}/{r['episodes']:<5d} {r['outcome_changed']:>10d}  "
              f"{s['simulator']:>3d} / {s['normalisation']:>3d} / {s['policy']:>3d}{'':14s}{step:>5s}"
              f"  {r['median_largest_obs_difference']:.2g}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO / "benchmarks"))
    from harness.outcome_pool import refused_in_one_line

    sys.exit(refused_in_one_line(main))
