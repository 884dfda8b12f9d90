"""Policies trained on stock envs, evaluated as a user would, beside plain Monte Carlo on the stock env itself.

For each case: ``advgym-evaluate`` as a user types it (timed, wall-clock under whatever load the
machine has), and an independent plain Monte Carlo that runs the policy on ``gym.make(env_id,
**env_config)`` itself — the stock env and its own reset, not advgym's domain — counting crashes
(``info["crashed"]``) or, where the env has no such flag, terminations. Both are resumable: the
evaluation through its own episode log, the Monte Carlo through a JSON-lines file of episodes.

    python benchmarks/stock_envs.py mc --case highway-fast-dqn        # plain MC on highway-fast-v0
    python benchmarks/stock_envs.py evaluate --case highway-fast-dqn  # advgym-evaluate, timed
    python benchmarks/stock_envs.py record --case highway-fast-dqn    # the record again, from its report.json
    python benchmarks/stock_envs.py draws --case highway-fast-dqn     # P_X draws/s: reset, scene, in processes
    python benchmarks/stock_envs.py table                             # benchmarks/results/stock_envs.md

Monte Carlo stops at ``--episodes`` (default 1,000) or, with ``--min-failures k``, at the first
50-episode boundary with at least k failures; the record says which. Its interval is
Clopper–Pearson's at 95 % (computed as for a fixed number of episodes). ``--batch B`` runs B stock envs
in lockstep with one batched ``model.predict(obs, deterministic=True)`` per step (SB3's own call, no
advgym code on the policy's path): the same episodes, B at a time, for long ones (1,000-step pendulums).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from scipy import stats

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
CHUNK = 50


@dataclass(frozen=True)
class Case:
    """One policy on its stock env, and the advgym-evaluate command a user types for it."""

    policy: str
    env: str
    env_config: dict[str, Any] = field(default_factory=dict)
    evaluate_args: tuple[str, ...] = ()
    pythonpath: str = ""
    """A folder to put on PYTHONPATH (the user's own env module), relative to the repository."""
    mc_seed: int = 1000
    """First episode seed of the Monte Carlo (the evaluation uses seed 0 and its own streams)."""
    mc_of: str | None = None
    """Another case whose Monte Carlo is this one's too (the same policy on the same env)."""


def _idp_harder(*extra: str) -> Case:
    """The committed InvertedDoublePendulum PPO with ``--harder-starts`` and ``extra``, beside idp-ppo's Monte Carlo."""
    return Case(policy="examples/agents/idp_ppo_s0/model.zip", env="InvertedDoublePendulum-v5",
                evaluate_args=("--mode", "estimate", "--harder-starts", *extra), mc_of="idp-ppo")  # fmt: skip


CASES = {
    "highway-fast-dqn": Case(
        policy="examples/agents/highway_fast_dqn_s0/model.zip",
        env="highway-fast-v0",
        evaluate_args=("--mode", "estimate", "--continuation-episodes", "50", "--episodes", "50"),
    ),
    "highway-fast-dqn-12k": Case(
        policy="examples/agents/highway_fast_dqn_12k_s0/model.zip",
        env="highway-fast-v0",
        evaluate_args=("--episodes", "100", "--seed", "0", "--workers", "1"),
    ),
    "idp-ppo": Case(
        policy="examples/agents/idp_ppo_s0/model.zip",
        env="InvertedDoublePendulum-v5",
        evaluate_args=("--mode", "estimate"),
    ),
    "idp-ppo-harder": _idp_harder(),
    **{f"idp-ppo-harder-{t}": _idp_harder("--episodes", str(t)) for t in (3000, 10000, 20000)},
    "drift-ppo": Case(
        policy="examples/agents/drift_ppo_s0/model.zip",
        env="drift_env:Drift-v0",
        evaluate_args=("--mode", "estimate"),
        pythonpath="examples/custom_env",
    ),
}


def _env_for_mc(case: Case) -> gym.Env:
    if case.pythonpath:
        sys.path.insert(0, str(ROOT / case.pythonpath))
    return gym.make(case.env, disable_env_checker=True, **case.env_config)


def _run_lockstep(envs: list[gym.Env], act: Any, seeds: list[int], *, batched: bool) -> list[dict[str, Any]]:
    """One episode per env, from ``env.reset(seed)``, stepped together; ``act`` takes one obs or a batch."""
    obs = [env.reset(seed=seed)[0] for env, seed in zip(envs, seeds, strict=True)]
    results: list[dict[str, Any] | None] = [None] * len(envs)
    lengths = [0] * len(envs)
    while active := [i for i, r in enumerate(results) if r is None]:
        actions = act(np.stack([obs[i] for i in active])) if batched else [act(obs[i]) for i in active]
        for i, action in zip(active, actions, strict=True):
            obs[i], _, terminated, truncated, info = envs[i].step(action)
            lengths[i] += 1
            if terminated or truncated:
                failure = bool(info["crashed"]) if "crashed" in info else bool(terminated)
                results[i] = {"seed": seeds[i], "failure": failure, "length": lengths[i]}
    return [r for r in results if r is not None]


def run_mc(name: str, episodes: int, min_failures: int | None, batch: int = 1) -> dict[str, Any]:
    """Plain Monte Carlo of the case's policy on the stock env; resumable through ``stock_envs_<name>_mc.jsonl``."""
    import highway_env  # noqa: F401  (registers highway-env's ids)

    from advgym.engine.policies import load_policy

    case = CASES[name]
    log = RESULTS / f"stock_envs_{name}_mc.jsonl"
    done = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    policy = load_policy(ROOT / case.policy)
    envs = [_env_for_mc(case) for _ in range(batch)]

    def act(obs: np.ndarray) -> Any:
        if batch == 1:
            return policy(obs)
        normalized = obs if policy.obs_norm is None else policy.obs_norm(obs)
        return policy.model.predict(normalized, deterministic=True)[0]

    start, stop = time.time(), "episodes"
    with log.open("a") as out:
        while len(done) < episodes:
            if min_failures is not None and len(done) % CHUNK == 0 and sum(e["failure"] for e in done) >= min_failures:
                stop = "failures"
                break
            seeds = [case.mc_seed + len(done) + i for i in range(min(batch, episodes - len(done)))]
            for episode in _run_lockstep(envs[: len(seeds)], act, seeds, batched=batch > 1):
                done.append(episode)
                out.write(json.dumps(episode) + "\n")
            out.flush()
    n, k = len(done), sum(e["failure"] for e in done)
    ci = stats.binomtest(k, n).proportion_ci(0.95, method="exact")
    record = {
        "case": name, "policy": case.policy, "env": case.env, "env_config": case.env_config,
        "episodes": n, "failures": k, "p": k / n, "ci_low": ci.low, "ci_high": ci.high,
        "stopped_by": stop if n < episodes else "episodes", "seeds": [case.mc_seed, case.mc_seed + n - 1],
        "wall_time_s_this_run": time.time() - start, "batch": batch,
    }  # fmt: skip
    (RESULTS / f"stock_envs_{name}_mc.json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"{name}: plain MC p = {k}/{n} = {k / n:.4g}, 95% CI [{ci.low:.3g}, {ci.high:.3g}] ({stop})")
    return record


def run_evaluate(name: str) -> dict[str, Any]:
    """``advgym-evaluate`` on the case as a user types it, timed; reads its report.json."""
    case = CASES[name]
    out = ROOT / "runs" / f"stock_envs_{name}"
    command = ["advgym-evaluate", "--policy", case.policy, "--env", case.env]
    if case.env_config:
        command += ["--env-config", json.dumps(case.env_config)]
    command += [*case.evaluate_args, "--no-progress", "--out", str(out.relative_to(ROOT))]
    env = dict(os.environ)
    if case.pythonpath:
        env["PYTHONPATH"] = os.pathsep.join(p for p in (case.pythonpath, env.get("PYTHONPATH", "")) if p)
    start = time.time()
    subprocess.run(command, cwd=ROOT, env=env, check=True)
    prefix = f"PYTHONPATH={case.pythonpath} " if case.pythonpath else ""
    return record_evaluation(name, prefix + shlex.join(command[:-2]), time.time() - start)


def record_evaluation(name: str, command: str, wall_time_s: float) -> dict[str, Any]:
    """The evaluation's record from its report.json: the command, its wall-clock, the estimate and interval."""
    report = json.loads((ROOT / "runs" / f"stock_envs_{name}" / "report.json").read_text())
    estimate = next(iter(report["estimates"].values()))
    data, cost = report.get("dataset") or {}, report["avf"].get("cost", {})
    record = {
        "case": name, "command": command, "wall_time_s": wall_time_s,
        "env": report["inputs"]["env_id"], "env_config": report["inputs"]["env_config"],
        "p": estimate["p"], "ci_low": estimate["ci_low"], "ci_high": estimate["ci_high"],
        "episodes": estimate["episodes"], "failures": estimate["failures"],
        "continuation_episodes": cost.get("continuation_episodes", data.get("episodes")),
        "training_episodes": data["episodes"] if data.get("source") == "training" else 0,
        "total_episodes": report["avf"]["cost"]["total_episodes"],
        "plain_mc_width_same_total": clopper_pearson_width(estimate["p"], report["avf"]["cost"]["total_episodes"]),
        "std_error": estimate.get("std_error"), "max_failure_weight": estimate.get("max_weight"),
        "plain_mc_std_error_same_total": float(np.sqrt(estimate["p"] * (1 - estimate["p"])
                                                       / report["avf"]["cost"]["total_episodes"])),
        "timings_s": report["timings"],
    }  # fmt: skip
    record["width_ratio"] = (estimate["ci_high"] - estimate["ci_low"]) / record["plain_mc_width_same_total"]
    (RESULTS / f"stock_envs_{name}_evaluate.json").write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record, indent=2))
    return record


def clopper_pearson_width(p: float, episodes: int) -> float:
    """Width of plain Monte Carlo's 95 % Clopper-Pearson interval at failure rate p over this many episodes."""
    ci = stats.binomtest(round(p * episodes), episodes).proportion_ci(0.95, method="exact")
    return float(ci.high - ci.low)


def time_draws(name: str, n: int = 2000, rounds: int = 3) -> dict[str, Any]:
    """P_X draws per second on the case's domain: the stock env's full reset, the scene alone, the scene in processes.

    Each round times, one after the other, 200 full ``reset(seed=s)`` of the stock env, n scenes drawn in
    this process (what a draw ran before it forked) and n scenes drawn as users get them (forked into one
    process per usable core); the record holds every round and the medians.
    """
    from advgym.wrappers import domain_for, stock_highway

    from advgym.engine.envs import get_initial_condition_wrapper

    case = CASES[name]
    if case.pythonpath:
        sys.path.insert(0, str(ROOT / case.pythonpath))
    domain, kwargs = domain_for(case.env, case.env_config)
    wrapper = get_initial_condition_wrapper(gym.make(domain, **(kwargs or {})))
    rates: dict[str, list[float]] = {"stock reset": [], "scene, this process": [], "scene, processes": []}
    for k in range(rounds):
        if isinstance(wrapper, stock_highway.StockHighwayScenario):
            stock = gym.make(wrapper.env_id, config=dict(wrapper.highway_config))
            start = time.perf_counter()
            for s in range(200):
                stock.reset(seed=k * 1000 + s)
            rates["stock reset"].append(200 / (time.perf_counter() - start))
        serial = stock_highway._draw_processes
        stock_highway._draw_processes = lambda n: 1  # type: ignore[assignment]
        try:
            start = time.perf_counter()
            here = wrapper.sample_initial_conditions(n, np.random.default_rng(k))
            rates["scene, this process"].append(n / (time.perf_counter() - start))
        finally:
            stock_highway._draw_processes = serial
        start = time.perf_counter()
        forked = wrapper.sample_initial_conditions(n, np.random.default_rng(k))
        rates["scene, processes"].append(n / (time.perf_counter() - start))
        assert np.array_equal(here, forked), "the forked draws differ from this process's"
        print(k, {key: round(v[-1], 1) for key, v in rates.items() if v}, flush=True)
    record = {
        "case": name, "draws": n, "rounds": rounds, "processes": stock_highway._draw_processes(n),
        "load_average": os.getloadavg(), "draws_per_s": rates,
        "median_draws_per_s": {key: float(np.median(v)) for key, v in rates.items() if v},
    }  # fmt: skip
    (RESULTS / f"stock_envs_{name}_draws.json").write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record["median_draws_per_s"]))
    return record


def table() -> str:
    """The Markdown table of every case with both records."""
    rows = [
        "| case | command | wall-clock (under load) | advgym estimate [95 % CI] "
        "| plain MC on the stock env [95 % CI] | covered | width ÷ plain MC's at the same total episodes |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in CASES:
        mc_name = CASES[name].mc_of or name
        paths = [RESULTS / f"stock_envs_{name}_evaluate.json", RESULTS / f"stock_envs_{mc_name}_mc.json"]
        if not paths[1].exists():
            continue
        mc = json.loads(paths[1].read_text())
        stop = "≥ 30 failures" if mc["stopped_by"] == "failures" else f"{mc['episodes']:,} episodes"
        mc_text = (
            f"{mc['failures']}/{mc['episodes']} = {mc['p']:.3g} [{mc['ci_low']:.3g}, {mc['ci_high']:.3g}] ({stop})"
        )
        if not paths[0].exists():
            case = CASES[name]
            rows.append(f"| {name} | `advgym-evaluate --policy {case.policy} --env {case.env} "
                        f"{shlex.join(case.evaluate_args)}` | not completed | — | {mc_text} | — | — |")  # fmt: skip
            continue
        ev = json.loads(paths[0].read_text())
        covered = ev["ci_low"] <= mc["p"] <= ev["ci_high"]
        total = ev.get("total_episodes")
        ratio = "—" if "width_ratio" not in ev else f"{ev['width_ratio']:.2f} ({total:,} episodes in all)"
        data = f"{ev['continuation_episodes']} continuation episodes"
        if ev.get("training_episodes"):
            data = f"the AVF fitted on {ev['training_episodes']:,} recorded training episodes, no continuation"
        rows.append(
            f"| {name} | `{ev['command']}` | {ev['wall_time_s'] / 60:.1f} min | {ev['p']:.3g} "
            f"[{ev['ci_low']:.3g}, {ev['ci_high']:.3g}] ({ev['episodes']} episodes; {data}) | "
            f"{mc_text} | {'yes' if covered else 'no'} | {ratio} |"
        )
    text = "\n".join(rows) + "\n"
    (RESULTS / "stock_envs.md").write_text(text)
    print(text)
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("mc", "evaluate", "record", "draws", "table"))
    parser.add_argument("--case", choices=tuple(CASES))
    parser.add_argument("--episodes", type=int, default=1000, help="Monte Carlo episodes at most")
    parser.add_argument("--min-failures", type=int, help="stop the Monte Carlo at a 50-episode boundary with this many")
    parser.add_argument("--batch", type=int, default=1, help="stock envs stepped in lockstep, one batched forward")
    args = parser.parse_args()
    if args.what == "table":
        table()
        return
    if args.case is None:
        parser.error("--case is required for mc and evaluate")
    if args.what == "mc" and CASES[args.case].mc_of:
        parser.error(f"{args.case}'s Monte Carlo is {CASES[args.case].mc_of}'s: run mc --case {CASES[args.case].mc_of}")
    if args.what == "draws":
        time_draws(args.case)
    elif args.what == "record":  # rebuild the record from report.json, keeping the timed command
        old = json.loads((RESULTS / f"stock_envs_{args.case}_evaluate.json").read_text())
        record_evaluation(args.case, old["command"], old["wall_time_s"])
    elif args.what == "mc":
        np.seterr(all="ignore")
        run_mc(args.case, args.episodes, args.min_failures, args.batch)
    else:
        run_evaluate(args.case)


if __name__ == "__main__":
    main()
