"""Ablation of AVF-guided hardening on CartPole and highway: the same PPO run with and without the curriculum.

Both arms are ``examples/train_hardened.py`` with the same seed and step budget; the plain arm has
β = 0, which is plain P_X training step for step (``tests/test_curriculum.py`` checks that β = 0
gives the same dataset and the same weights as ``AVFDataCallback`` alone). Each final agent is then
measured by :class:`advgym.VMCEstimator` under the domain's default P_X (Clopper–Pearson 95 %
interval), and, because a trained CartPole agent's failures start in the 5 % wide-box component
of P_X (``benchmarks/results/strata_cartpole.md``), also under that component alone
(``hard_fraction=1``), where they are ≈ 20× more frequent and the comparison has more power. The
policy is :func:`advgym.engine.policies.load_policy`'s (the forward pass run directly: the same deterministic
actions as ``model.predict``, faster; :mod:`advgym.engine.forward`).

    nice -n 10 python benchmarks/hardening_ablation.py --seeds 0 1 2 3 4 --arms plain current final
    python benchmarks/hardening_ablation.py --domain highway --arms plain final --timesteps 200000 \
        --episodes 10000 --hard-episodes 2000

On highway (``--domain highway``: PPO with ``examples/train_highway.py``'s hyperparameters and its
collision penalty of 50, 4 sub-envs, checkpoints every 20k steps) an episode costs ≈ 10× a
CartPole one and nearly all failures start in the 5 % of hard scenes, so p under P_X is measured by
component: ``--episodes`` on the benign scenes alone (``hard_fraction=0``), ``--hard-episodes`` on
the hard ones alone (``hard_fraction=1``), p = 0.05 p_hard + 0.95 p_benign with the mixture of the
components' 97.5 % Clopper–Pearson intervals (a 95 % interval, Bonferroni). The runs are the
committed agents ``examples/agents/highway_{plain,hardened}_s<seed>`` (trained here when missing),
and each component's episodes are an outcome pool (``benchmarks/pools/highway/<run>-final@hard``,
``@benign``; pool seed 0, so both arms meet the same x and episode seeds), built or continued here
and reused by ``benchmarks/rare_regime.py``.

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

from harness.outcome_pool import mixture_interval  # noqa: E402
from train_hardened import Config  # noqa: E402
from train_hardened import main as train  # noqa: E402

from advgym import FailureDataset, VMCEstimator  # noqa: E402
from advgym.engine.envs import EnvSpec  # noqa: E402
from advgym.engine.policies import load_policy  # noqa: E402
from advgym.estimation import RolloutOptions  # noqa: E402

RESULTS = REPO / "benchmarks" / "results"
DOMAINS: dict[str, dict[str, Any]] = {
    "cartpole": {"env_id": "advgym/CartPole-v0", "config": {}, "hard_fraction": 0.05, "by_component": False},
    "highway": {
        "env_id": "advgym/Highway-v0",
        # examples/train_highway.py's PPO (the committed highway agent's recipe) in train_hardened's terms.
        "config": {"env_id": "advgym/Highway-v0", "env_config": '{"collision_reward": -50}', "n_envs": 4,
                   "max_noise": 0.4, "checkpoint_freq": 20_000, "learning_rate": 5e-4, "n_steps": 128,
                   "batch_size": 64, "n_epochs": 10, "gamma": 0.8, "gae_lambda": 0.95, "net_arch": "[256, 256]"},
        "hard_fraction": 0.05,
        "by_component": True,
        # The agents are committed (examples/agents/highway_*_s<seed>) and measured on outcome pools
        # (benchmarks/pools/highway/<run>-final@hard and @benign), which the rare-regime benchmark reuses.
        "run_root": REPO / "examples" / "agents",
    },
}  # fmt: skip
"""Per domain: the env, the training configuration beyond train_hardened's defaults, P_X's hard share,
and whether p under P_X is measured by component (see the module docstring)."""


def train_arm(config: Config) -> dict[str, Any]:
    """Train one arm (or reuse a finished run directory); return its training-time numbers."""
    run_dir = Path(config.run_dir)
    done = run_dir / "train.json"
    if done.is_file() and _same_run(json.loads(done.read_text())["config"], asdict(config)):
        return json.loads(done.read_text())
    start = time.perf_counter()
    train(config)
    return record_run(config, time.perf_counter() - start)


def record_run(config: Config, wall: float) -> dict[str, Any]:
    """Write ``train.json`` (the settings, wall time, episodes and failures by source, refits) for a finished run.

    A run trained outside this script with the same settings (``examples/train_hardened.py``) is
    adopted by calling this on it, with its wall time measured some other way.
    """
    run_dir = Path(config.run_dir)
    done = run_dir / "train.json"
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


def _same_run(recorded: dict[str, Any], wanted: dict[str, Any]) -> bool:
    """Whether a finished run has these settings (its directory aside; θ does not matter when β = 0)."""
    ignore = {"run_dir"} | ({"theta"} if wanted["beta"] == 0 else set())
    return {k: v for k, v in recorded.items() if k not in ignore} == {
        k: v for k, v in wanted.items() if k not in ignore
    }


def measure(model_path: Path, env_id: str, env_kwargs: dict[str, Any], episodes: int, seed: int) -> dict[str, Any]:
    """VMC of the final agent on ``env_id`` with ``env_kwargs`` (cached beside the model)."""
    cache = model_path.with_name(f"vmc-{json.dumps(env_kwargs, sort_keys=True)}-{episodes}-{seed}.json")
    if cache.is_file():
        return json.loads(cache.read_text())
    start = time.perf_counter()
    policy = load_policy(model_path)
    env = EnvSpec(env_id=env_id, kwargs=env_kwargs).make
    est = VMCEstimator().estimate(
        policy, env, episodes=episodes, seed=seed, rollout=RolloutOptions(workers=1, progress=False)
    )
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


def measure_pool(model_path: Path, component: str, episodes: int) -> dict[str, Any]:
    """p of the final agent on one highway component, from its outcome pool (built, or continued, here)."""
    from harness.agents import Agent, pool_dir
    from harness.pool_builder import build

    run = model_path.parent
    agent = Agent(
        f"{run.name}-final@{component}",
        str(model_path.resolve().relative_to(REPO)),
        min_episodes=episodes,
        min_failures=0,
        max_episodes=episodes,
        env_config={"hard_fraction": 1.0 if component == "hard" else 0.0},
    )
    start = time.perf_counter()
    pool = build(pool_dir("highway", agent.name), DOMAINS["highway"]["env_id"], agent, seed=0, block_size=200)
    summary = pool.summary()
    return {
        "p": summary["p"],
        "ci_low": summary["p_ci95"][0],
        "ci_high": summary["p_ci95"][1],
        "failures": summary["failures"],
        "episodes": summary["episodes"],
        "env_kwargs": agent.env_config,
        "pool": str(pool_dir("highway", agent.name).relative_to(REPO)),
        "wall_s": time.perf_counter() - start,
    }


def mixed(hard: dict[str, Any], benign: dict[str, Any], hard_fraction: float) -> dict[str, Any]:
    """p under P_X from its two components, with the mixture of their 97.5 % intervals (95 %, Bonferroni)."""
    w = np.array([hard_fraction, 1 - hard_fraction])
    low, high = mixture_interval([(m["failures"], m["episodes"]) for m in (hard, benign)], w)
    return {
        "p": float(w @ [hard["p"], benign["p"]]),
        "ci_low": low,
        "ci_high": high,
        "failures": f"{hard['failures']}+{benign['failures']}",
        "episodes": f"{hard['episodes']}+{benign['episodes']}",
    }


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
        if len(values) > 1:
            cells.append(f"{values.mean():.2e} ± {values.std(ddof=1) / np.sqrt(len(values)):.1e}")
        else:  # one seed: no spread across seeds to give
            cells.append(f"{values.mean():.2e} (one seed)")
    below = sum(r["p_x"]["ci_high"] < 1e-3 for r in mine)
    return f"| {ARMS[arm][0]} | {len(mine)} | {cells[0]} | {cells[1]} | {below} |"


def write_report(rows: list[dict[str, Any]], args: argparse.Namespace, keep: str) -> str:
    arms = " ".join(args.arms)
    preset = DOMAINS[args.domain]
    command = (
        f"`python benchmarks/hardening_ablation.py{'' if args.domain == 'cartpole' else ' --domain ' + args.domain} "
        f"--seeds {' '.join(map(str, args.seeds))} --arms {arms} --timesteps {args.timesteps} "
        f"--episodes {args.episodes} --hard-episodes {args.hard_episodes} --beta {args.beta}`"
    )
    if args.domain == "cartpole":
        setting = (
            f"(PPO with `examples/train_hardened.py`'s defaults: 8 sub-envs, noise 0–0.4, {args.timesteps:,} steps; "
            f"the curriculum refits every {args.refit_every:,} steps, α = 1, β = {args.beta}). Each seed trains every "
            "arm with the same seed and budget. p is the final deterministic agent's failure probability by VMC "
            "with its Clopper–Pearson 95 % interval (failures/episodes): *P_X* is the default P_X (95 % nominal "
            "box, 5 % wide box), *wide box* its 5 % component alone (`hard_fraction=1`)."
        )
        columns = "| seed | arm | p under P_X | p on the wide box |"
    else:
        setting = (
            f"(PPO with `examples/train_highway.py`'s recipe in `train_hardened.py`: {json.dumps(preset['config'])}, "
            f"{args.timesteps:,} steps; the curriculum refits every {args.refit_every:,} steps, α = 1, "
            f"β = {args.beta}). Each seed trains every arm with the same seed and budget. p is the final "
            "deterministic agent's failure probability per component, from its outcome pools (pool seed 0: the same "
            "x and episode seeds for both arms), with Clopper–Pearson intervals (failures/episodes): *hard "
            "scenes* (`hard_fraction=1`), *benign scenes* (`hard_fraction=0`), and "
            f"*P_X* = {preset['hard_fraction']:g} · hard + {1 - preset['hard_fraction']:g} · benign with the "
            "mixture of the components' 97.5 % intervals (95 %, Bonferroni)."
        )
        columns = "| seed | arm | p under P_X | p on the hard scenes | p on the benign scenes |"
    lines = [
        f"# AVF-guided hardening on {args.domain}: with and without the curriculum",
        "",
        f"{command} {setting}"
        + (
            f" Evaluation seed {args.eval_seed}: the same x and episode seeds for every agent."
            if args.domain == "cartpole"
            else ""
        ),
        "",
        columns + " training failures: P_X / proposal | refits | train wall |",
        "|---|---|---|---|" + ("---|" if args.domain != "cartpole" else "") + "---|---|---|",
    ]
    for row in sorted(rows, key=lambda r: (r["seed"], list(ARMS).index(r["arm_key"]))):
        t = row["train"]
        eps, fails = t["episodes"], t["failures"]
        train_cell = f"{fails['p_x']}/{eps['p_x']}" + (
            f" / {fails['proposal']}/{eps['proposal']}" if eps["proposal"] else " / –"
        )
        benign = f" {_fmt(row['benign'])} |" if "benign" in row else ""
        lines.append(
            f"| {row['seed']} | {row['arm']} | {_fmt(row['p_x'])} | {_fmt(row['wide'])} |{benign} {train_cell} | "
            f"{_refit_summary(t['refits'])} | {t['train_wall_s']:.0f} s |"
        )
    lines += [
        "",
        "Over seeds (mean ± standard error across seeds, which is the uncertainty that matters for "
        '"does the curriculum help a PPO run"; the intervals above cover evaluation noise only):',
        "",
        f"| arm | seeds | mean p under P_X | mean p on the {'wide box' if args.domain == 'cartpole' else 'hard scenes'}"
        " | seeds with P_X upper bound < 1e-3 |",
        "|---|---|---|---|---|",
        *[_summary(rows, arm) for arm in args.arms],
    ]
    return "\n".join(lines) + "\n" + keep


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domain", choices=sorted(DOMAINS), default="cartpole")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--arms", nargs="+", choices=list(ARMS), default=["plain", "current"])
    parser.add_argument("--timesteps", type=int, default=100_000)
    parser.add_argument("--beta", type=float, default=0.25)
    parser.add_argument("--refit-every", type=int, default=10_000)
    parser.add_argument(
        "--episodes", type=int, default=50_000, help="VMC episodes under the default P_X (highway: benign scenes)"
    )
    parser.add_argument("--hard-episodes", type=int, default=20_000, help="VMC episodes on the hard component")
    parser.add_argument("--eval-seed", type=int, default=12345)
    parser.add_argument("--run-root", default=None, help="default runs/hardening-ablation[-DOMAIN]")
    parser.add_argument("--out", default=None, help="default benchmarks/results/hardening_DOMAIN.md")
    args = parser.parse_args()
    preset = DOMAINS[args.domain]
    suffix = "" if args.domain == "cartpole" else f"-{args.domain}"
    args.run_root = args.run_root or str(preset.get("run_root", REPO / "runs" / f"hardening-ablation{suffix}"))
    args.out = args.out or str(RESULTS / f"hardening_{args.domain}.md")
    env_id = preset["env_id"]
    rows = []
    for seed in args.seeds:
        for arm in args.arms:
            label, curriculum, theta = ARMS[arm]
            beta = args.beta if curriculum else 0.0
            name = "plain" if not curriculum else f"beta{beta:g}" + ("-final" if theta == "final" else "")
            run_name = f"s{seed}-{name}"
            if args.domain != "cartpole":  # committed agents: examples/agents/highway_hardened_s0, ...
                kind = "plain" if not curriculum else "hardened" + ("" if theta == "final" else "_current")
                run_name = f"{args.domain}_{kind}_s{seed}"
            config = replace(
                Config(),
                **preset["config"],
                run_dir=str(Path(args.run_root) / run_name),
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
            }
            if preset["by_component"]:
                row["wide"] = measure_pool(model, "hard", args.hard_episodes)
                row["benign"] = measure_pool(model, "benign", args.episodes)
                row["p_x"] = mixed(row["wide"], row["benign"], preset["hard_fraction"])
            else:
                row["wide"] = measure(model, env_id, {"hard_fraction": 1.0}, args.hard_episodes, args.eval_seed)
                row["p_x"] = measure(model, env_id, {}, args.episodes, args.eval_seed)
            print(
                f"seed {seed} {label}: P_X {_fmt(row['p_x'])}, hard component {_fmt(row['wide'])}, "
                f"train {summary['train_wall_s']:.0f} s, {_refit_summary(summary['refits'])}",
                flush=True,
            )
            rows.append(row)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    old = out.read_text() if out.is_file() else ""
    keep = old[old.index(READING) :] if READING in old else ""
    out.write_text(write_report(rows, args, keep))
    # The highway runs are committed agent directories: their numbers go beside the report instead.
    numbers = Path(args.run_root) / "results.json" if args.domain == "cartpole" else out.with_suffix(".json")
    numbers.write_text(json.dumps(rows, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
