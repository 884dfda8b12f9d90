"""Ablation of AVF-guided hardening on CartPole: the same PPO run with and without the curriculum.

Both arms are ``examples/train_hardened.py`` with the same seed and step budget; the plain arm has
β = 0, which is plain P_X training step for step (``tests/test_curriculum.py`` checks that β = 0
gives the same dataset and the same weights as ``AVFDataCallback`` alone). Each final agent is then
measured by :class:`advgym.VMCEstimator` under the domain's default P_X (Clopper–Pearson 95 %
interval), and, because a trained CartPole agent's failures start in the 5 % wide-box component
of P_X (``benchmarks/results/strata_cartpole.md``), also under that component alone
(``hard_fraction=1``), where they are ≈ 20× more frequent and the comparison has more power. The
policy is :func:`fast_policy.pool_policy` (the same deterministic actions as ``model.predict``,
≈ 10× faster; ``benchmarks/fast_policy.py``).

    nice -n 10 python benchmarks/hardening_ablation.py --seeds 0 1 2 3 4 --arms plain current final

Arms: ``plain`` (β = 0), ``current`` (the curriculum with θ = (progress, sub-env noise)) and
``final`` (θ = the final agent, progress 1 and noise 0: the default). Prints each agent's numbers
and writes ``benchmarks/results/hardening_cartpole.md``: the tables are regenerated, a hand-written
part from ``## Reading`` on is kept. Training runs, each VMC result and ``results.json`` go to
``--run-root`` (default ``runs/hardening-ablation``) and are reused, so a rerun with more seeds only
runs what is new.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO / "examples"))

from fast_policy import pool_policy  # noqa: E402
from train_hardened import Config  # noqa: E402
from train_hardened import main as train  # noqa: E402

from advgym import FailureDataset, VMCEstimator  # noqa: E402
from advgym.envs import EnvSpec  # noqa: E402

ENV_ID = "advgym/CartPole-v0"
RESULTS = REPO / "benchmarks" / "results"


def train_arm(config: Config) -> dict[str, Any]:
    """Train one arm (or reuse a finished run directory); return its training-time numbers."""
    run_dir = Path(config.run_dir)
    done = run_dir / "train.json"
    if done.is_file() and json.loads(done.read_text())["config"] == asdict(config):
        return json.loads(done.read_text())
    start = time.perf_counter()
    train(config)
    wall = time.perf_counter() - start
    ds = FailureDataset.load(run_dir / "dataset")
    refits_path = run_dir / "curriculum" / "refits.json"
    refits = json.loads(refits_path.read_text()) if refits_path.is_file() else []
    summary = {
        "config": asdict(config),
        "train_wall_s": wall,
        "episodes": {"p_x": int((ds.source == 0).sum()), "proposal": int((ds.source == 1).sum())},
        "failures": {"p_x": int(ds.failure[ds.source == 0].sum()), "proposal": int(ds.failure[ds.source == 1].sum())},
        "refits": refits,
    }
    done.write_text(json.dumps(summary, indent=2))
    return summary


def measure(model_path: Path, env_kwargs: dict[str, Any], episodes: int, seed: int) -> dict[str, Any]:
    """VMC of the final agent on CartPole with ``env_kwargs`` (cached beside the model)."""
    cache = model_path.with_name(f"vmc-{json.dumps(env_kwargs, sort_keys=True)}-{episodes}-{seed}.json")
    if cache.is_file():
        return json.loads(cache.read_text())
    start = time.perf_counter()
    policy = pool_policy(model_path)
    env = EnvSpec(env_id=ENV_ID, kwargs=env_kwargs).make
    est = VMCEstimator().estimate(policy, env, episodes=episodes, seed=seed, workers=1, progress=False)
    result = {
        "p": est.p,
        "ci_low": est.ci_low,
        "ci_high": est.ci_high,
        "failures": est.failures,
        "episodes": est.episodes,
        "env_kwargs": env_kwargs,
        "seed": seed,
        "wall_s": time.perf_counter() - start,
    }
    cache.write_text(json.dumps(result, indent=2))
    return result


def _fmt(m: dict[str, Any]) -> str:
    return f"{m['p']:.2e} [{m['ci_low']:.2e}, {m['ci_high']:.2e}] ({m['failures']}/{m['episodes']})"


def _refit_summary(refits: list[dict[str, Any]]) -> str:
    fitted = [r for r in refits if r["fitted"]]
    if not fitted:
        return "no fit"
    times = [r["wall_time_s"] for r in fitted]
    aucs = [r["held_out_auc"] for r in fitted if r["held_out_auc"] is not None]
    return (
        f"{len(fitted)} fits, {min(times):.1f}–{max(times):.1f} s (total {sum(times):.0f} s), "
        f"held-out AUC {min(aucs):.2f}–{max(aucs):.2f}"
    )


ARMS = {
    "plain": ("plain (β = 0)", False, "current"),
    "current": ("curriculum, θ = current", True, "current"),
    "final": ("curriculum, θ = final", True, "final"),
}
"""Arm name: (label, with the curriculum, θ at which the AVF is queried)."""
READING = "\n## Reading"
"""The report's hand-written part starts here; a rerun regenerates what is above it and keeps the rest."""


def _summary(rows: list[dict[str, Any]], arm: str) -> str:
    """Mean over seeds of p under P_X and on the wide box, ± their standard error across seeds."""
    mine = [r for r in rows if r["arm"] == ARMS[arm][0]]
    cells = []
    for key in ("p_x", "wide"):
        values = np.array([r[key]["p"] for r in mine])
        se = values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else float("nan")
        cells.append(f"{values.mean():.2e} ± {se:.1e}")
    below = sum(r["p_x"]["ci_high"] < 1e-3 for r in mine)
    return f"| {ARMS[arm][0]} | {len(mine)} | {cells[0]} | {cells[1]} | {below} |"


def write_report(rows: list[dict[str, Any]], args: argparse.Namespace, keep: str) -> str:
    arms = " ".join(args.arms)
    lines = [
        "# AVF-guided hardening on CartPole: with and without the curriculum",
        "",
        f"`python benchmarks/hardening_ablation.py --seeds {' '.join(map(str, args.seeds))} --arms {arms} "
        f"--timesteps {args.timesteps} --episodes {args.episodes} --hard-episodes {args.hard_episodes} "
        f"--beta {args.beta}` (PPO with `examples/train_hardened.py`'s defaults: 8 sub-envs, noise 0–0.4, "
        f"{args.timesteps:,} steps; the curriculum refits every {args.refit_every:,} steps, α = 1, "
        f"β = {args.beta}). Each seed trains every arm with the same seed and budget. p is the final "
        "deterministic agent's failure probability by VMC with its Clopper–Pearson 95 % interval "
        "(failures/episodes): *P_X* is the default P_X (95 % nominal box, 5 % wide box), *wide box* its "
        f"5 % component alone (`hard_fraction=1`). Evaluation seed {args.eval_seed}: the same x and "
        "episode seeds for every agent.",
        "",
        "| seed | arm | p under P_X | p on the wide box | training failures: P_X / proposal | refits | train wall |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in sorted(rows, key=lambda r: (r["seed"], list(ARMS).index(r["arm_key"]))):
        t = row["train"]
        eps, fails = t["episodes"], t["failures"]
        train_cell = f"{fails['p_x']}/{eps['p_x']}" + (
            f" / {fails['proposal']}/{eps['proposal']}" if eps["proposal"] else " / –"
        )
        lines.append(
            f"| {row['seed']} | {row['arm']} | {_fmt(row['p_x'])} | {_fmt(row['wide'])} | {train_cell} | "
            f"{_refit_summary(t['refits'])} | {t['train_wall_s']:.0f} s |"
        )
    lines += [
        "",
        "Over seeds (mean ± standard error across seeds, which is the uncertainty that matters for "
        '"does the curriculum help a PPO run"; the intervals above cover evaluation noise only):',
        "",
        "| arm | seeds | mean p under P_X | mean p on the wide box | seeds with P_X upper bound < 1e-3 |",
        "|---|---|---|---|---|",
        *[_summary(rows, arm) for arm in args.arms],
    ]
    return "\n".join(lines) + "\n" + keep


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--arms", nargs="+", choices=list(ARMS), default=["plain", "current"])
    parser.add_argument("--timesteps", type=int, default=100_000)
    parser.add_argument("--beta", type=float, default=0.25)
    parser.add_argument("--refit-every", type=int, default=10_000)
    parser.add_argument("--episodes", type=int, default=50_000, help="VMC episodes under the default P_X")
    parser.add_argument("--hard-episodes", type=int, default=20_000, help="VMC episodes on the wide box")
    parser.add_argument("--eval-seed", type=int, default=12345)
    parser.add_argument("--run-root", default=str(REPO / "runs" / "hardening-ablation"))
    parser.add_argument("--out", default=str(RESULTS / "hardening_cartpole.md"))
    args = parser.parse_args()
    rows = []
    for seed in args.seeds:
        for arm in args.arms:
            label, curriculum, theta = ARMS[arm]
            beta = args.beta if curriculum else 0.0
            name = "plain" if not curriculum else f"beta{beta:g}" + ("-final" if theta == "final" else "")
            config = replace(
                Config(),
                run_dir=str(Path(args.run_root) / f"s{seed}-{name}"),
                total_timesteps=args.timesteps,
                seed=seed,
                beta=beta,
                refit_every=args.refit_every,
                theta=theta,
            )
            summary = train_arm(config)
            model = Path(config.run_dir) / "model.zip"
            row = {
                "seed": seed,
                "arm": label,
                "arm_key": arm,
                "train": summary,
                "p_x": measure(model, {}, args.episodes, args.eval_seed),
                "wide": measure(model, {"hard_fraction": 1.0}, args.hard_episodes, args.eval_seed),
            }
            print(
                f"seed {seed} {label}: P_X {_fmt(row['p_x'])}, wide box {_fmt(row['wide'])}, "
                f"train {summary['train_wall_s']:.0f} s, {_refit_summary(summary['refits'])}",
                flush=True,
            )
            rows.append(row)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    old = out.read_text() if out.is_file() else ""
    keep = old[old.index(READING) :] if READING in old else ""
    out.write_text(write_report(rows, args, keep))
    (Path(args.run_root) / "results.json").write_text(json.dumps(rows, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
