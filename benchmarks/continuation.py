"""An AVF from continuation data against one from the training data, on the committed outcome pools.

For each domain's final agent (``examples/agents/<domain>/model.zip``), the AVF is fitted twice:

* **training data**: the run's own dataset (what ``advgym-evaluate`` uses for a run directory),
  which costs no episodes at evaluation time. Its numbers are read from the committed
  ``results/failure_search_<domain>.json`` and ``results/risk_estimation_<domain>.json`` (the same
  AVF, ``harness.fit_avf`` seed 0, 200 search seeds and 1000 risk trials), not recomputed;
* **continuation**: :func:`advgym.data.continuation.continuation_dataset` — the final agent itself under
  ExplorationNoise at the default levels, on fresh P_X draws — for several budgets N. The budgets
  are prefixes of one run of the largest (episode j is fixed by (seed, j)), so the agent is run
  once, ``N_max`` episodes, and the data is kept in ``benchmarks/continuation-data/<domain>/``.

Both AVFs are queried at the final agent (θ = (1, 0)) and replayed on the agent's pool exactly as
``failure_search.py`` and ``risk_estimation.py`` do (the library's AVF adversary and estimator with
the pool as sampler and evaluator). The continuation's own N episodes are added to its cost:
search cost = N + episodes to the first failure; estimation cost = N + episodes to a
3-approximation at 95 %. The table also gives each AVF's quality gate (held-out log-loss against
the constant predictor's, held-out AUC) as ``advgym-evaluate`` would judge it.

    nice -n 10 taskset -c 0 python benchmarks/continuation.py            # all three domains
    python benchmarks/continuation.py --domain cartpole --trials 200
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from advgym.wrappers import EnvSource
from harness.agent_pools import AgentPool, load_agents
from harness.agents import REPO, RESULTS, get_domain
from harness.curves import avf_episodes, episodes_needed, grid, vmc_exact
from harness.outcome_pool import refused_in_one_line
from harness.search_costs import avf_search_cost

from advgym.avf.model import FitReport
from advgym.avf.quality import avf_quality
from advgym.avf.trainer import AVFTrainer, roc_auc
from advgym.common.hashing import file_sha256
from advgym.data.continuation import NOISE_LEVELS, continuation_dataset
from advgym.engine.envs import EnvSpec
from advgym.engine.policies import load_policy

DATA = REPO / "benchmarks" / "continuation-data"
BUDGETS = (250, 500, 1000, 2000)
DOMAINS = ("cartpole", "highway", "humanoid")


def final_agent(domain: str) -> AgentPool:
    agents = [a for a in load_agents(get_domain(domain)) if a.name.endswith("-final")]
    if not agents:
        raise SystemExit(f"{domain}: no committed pool for the final agent")
    return agents[0]


def continuation_data(agent: AgentPool, env_id: str, episodes: int, seed: int) -> tuple[Any, float]:
    """The agent's continuation dataset of ``episodes`` episodes (run once, then read from disk) and its wall time."""
    policy = REPO / agent.info["policy"]
    read = EnvSource(env_config=f"{agent.pool.directory}/meta.json: env_config")  # a data file's kwargs: no code
    spec = EnvSpec(env_id=env_id, kwargs=dict(agent.pool.meta.get("env_config") or {}), source=read)
    start = time.perf_counter()
    data = continuation_dataset(load_policy(policy), spec, DATA / agent.domain, episodes=episodes, seed=seed,
                                workers=1, progress=True, policy_key=file_sha256(policy))  # fmt: skip
    return data, time.perf_counter() - start


def evaluate_avf(
    agent: AgentPool, avf: Any, extra_episodes: int, vmc_need: int, n0: int, search_seeds: int, trials: int
) -> dict[str, Any]:
    """Search cost and estimation cost of ``avf`` on the agent's pool, ``extra_episodes`` added to both.

    The estimation horizon stops at 2 × VMC's episodes: an AVF that needs more loses to VMC by 2× or more
    whatever it needs (reported as "> horizon").
    """
    agent.avf = avf
    agent.scores = np.asarray(avf.predict(agent.pool.x, agent.theta), dtype=np.float64)
    search = avf_search_cost(agent, n0, list(range(search_seeds)))
    horizon = 2 * vmc_need
    _, _, need = avf_episodes(agent.pool, agent.scores, horizon, trials, 0, 40)
    fit = avf.fit_report
    total_est = None if need is None else need + extra_episodes
    return {
        "extra_episodes": extra_episodes,
        "search_episodes": search["mean_episodes"],
        "search_std_error": search["std_error"],
        "search_cost": search["mean_episodes"] + extra_episodes,
        "estimate_episodes_to_95": need,
        "estimate_horizon": horizon,
        "estimate_cost": total_est,
        "estimate_ratio": (vmc_need / total_est) if total_est else None,
        "pool_auc": roc_auc(agent.pool.failure, agent.scores),
        "fit": fit.to_dict(),
        "quality": avf_quality(fit),
        "trials": trials,
        "search_seeds": search_seeds,
    }


def training_row(domain: str) -> dict[str, Any]:
    """The training-data AVF's numbers, as committed by failure_search.py and risk_estimation.py (same AVF, seed 0)."""
    search = next(r for r in json.loads((RESULTS / f"failure_search_{domain}.json").read_text())["agents"]
                  if r["agent"].endswith("-final"))  # fmt: skip
    risk_file = json.loads((RESULTS / f"risk_estimation_{domain}.json").read_text())
    risk = next(r for r in risk_file["agents"] if r["agent"].endswith("-final"))
    fit = {k: v for k, v in search["avf_fit"].items() if k not in ("pool_auc", "fit_seconds")}
    need = risk["avf_episodes_to_95"]
    return {
        "extra_episodes": 0,
        "search_episodes": search["avf_episodes"],
        "search_cost": search["avf_episodes"],
        "estimate_episodes_to_95": need,
        "estimate_cost": need,
        "estimate_ratio": risk["ratio"],
        "pool_auc": search["avf_fit"]["pool_auc"],
        "fit": fit,
        "quality": avf_quality(FitReport.from_dict(fit)),
        "trials": risk_file["settings"]["trials"],
        "search_seeds": 200,
        "data": {"episodes": search["train_episodes"], "failures": search["train_failures"]},
        "source": "committed results (failure_search / risk_estimation)",
    }


def run_domain(domain: str, budgets: tuple[int, ...], search_seeds: int, trials: int, seed: int) -> dict[str, Any]:
    spec = get_domain(domain)
    agent = final_agent(domain)
    p = agent.p
    ts = grid(int(np.ceil(30 / p)), 40)
    vmc_need = episodes_needed(ts, vmc_exact(p, ts))
    assert vmc_need is not None
    print(f"[{domain}] p = {p:.3g}, VMC search 1/p = {1 / p:.0f}, VMC estimate {vmc_need}", flush=True)
    rows = {"training data": training_row(domain)}
    data, wall = continuation_data(agent, spec.env_id, max(budgets), seed)
    levels = data.theta[:, 1]
    per_level = {f"{v:g}": {"episodes": int((levels == v).sum()), "failures": int(data.failure[levels == v].sum())}
                 for v in NOISE_LEVELS}  # fmt: skip
    print(f"[{domain}] continuation: {len(data)} episodes in {wall:.0f} s; per level {per_level}", flush=True)
    for n in budgets:
        part = data.subset(slice(0, n))
        name = f"continuation N={n}"
        try:
            avf = AVFTrainer("mlp", seed=0).fit(part)
        except ValueError as e:  # no failure (or no success) in the training split
            rows[name] = {"extra_episodes": n, "error": str(e), "failures": int(part.failure.sum())}
            print(f"[{domain}] {name}: {e}", flush=True)
            continue
        rows[name] = evaluate_avf(agent, avf, n, vmc_need, spec.n_candidates, search_seeds, trials)
        rows[name]["data"] = {"episodes": n, "failures": int(part.failure.sum())}
        r = rows[name]
        print(f"[{domain}] {name}: search {r['search_cost']:.0f}, estimate {r['estimate_cost']}, "
              f"pool AUC {r['pool_auc']:.3f}, gate {r['quality']['decision']}", flush=True)  # fmt: skip
    return {
        "domain": domain, "p": p, "pool_episodes": len(agent.pool), "pool_failures": agent.pool.failures,
        "vmc_search": 1 / p, "vmc_estimate_episodes_to_95": vmc_need, "n_candidates": spec.n_candidates,
        "continuation_wall_s": wall, "continuation_seconds_per_episode": wall / len(data),
        "continuation_per_level": per_level, "rows": rows,
    }  # fmt: skip


def _cell(v: float | None, digits: str = ".0f") -> str:
    return "—" if v is None else format(v, digits)


def _need(row: dict[str, Any]) -> str:
    need = row["estimate_episodes_to_95"]
    return f"> {row['estimate_horizon']}" if need is None else str(need)


def markdown(results: list[dict[str, Any]], settings: dict[str, Any]) -> str:
    lines = ["# Continuation data against training data (final agents)", "",
             f"Made by `python benchmarks/continuation.py` ({settings['search_seeds']} search seeds, "
             f"{settings['trials']} risk trials per point, AVF mlp seed 0, continuation seed {settings['seed']}, "
             f"noise levels {', '.join(f'{v:g}' for v in NOISE_LEVELS)} in turn). Costs are episodes; a "
             "continuation's cost includes its own N episodes. Estimation cost: episodes to a 3-approximation "
             "at 95 %; ratio = VMC's over the AVF's.", ""]  # fmt: skip
    for r in results:
        lines += [f"## {r['domain']} (p = {r['p']:.2e}, pool {r['pool_episodes']} episodes, {r['pool_failures']} "
                  f"failures; VMC: search {r['vmc_search']:.0f}, estimate {_cell(r['vmc_estimate_episodes_to_95'])})",
                  "",
                  "| AVF data | data episodes (failures) | search: cost (to first failure) | estimate: cost "
                  "(episodes to 95 %) | ratio vs VMC | pool AUC | held-out AUC | log-loss / constant's | gate |",
                  "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for name, row in r["rows"].items():
            if "error" in row:
                lines.append(f"| {name} | {row['extra_episodes']} ({row['failures']}) | no AVF: {row['error']} "
                             "| | | | | | |")  # fmt: skip
                continue
            fit = row["fit"]
            auc = "—" if fit["held_out_auc"] is None else f"{fit['held_out_auc']:.3f}"
            lines.append(
                f"| {name} | {row['data']['episodes']} ({row['data']['failures']}) | {row['search_cost']:.0f} "
                f"({row['search_episodes']:.1f}) | {_cell(row['estimate_cost'])} "
                f"({_need(row)}) | {_cell(row['estimate_ratio'], '.2f')} | "
                f"{row['pool_auc']:.3f} | {auc} | {fit['held_out_log_loss']:.3g} / {fit['base_rate_log_loss']:.3g} "
                f"| {row['quality']['decision']} |"
            )
        per_level = ", ".join(f"{k}: {v['failures']}/{v['episodes']}" for k, v in r["continuation_per_level"].items())
        lines += ["", f"Continuation failures by noise level (N = {max(settings['budgets'])}): {per_level}; "
                  f"{r['continuation_seconds_per_episode']:.3f} s per episode here (1 worker, "
                  "core 0, shared machine).", ""]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", action="append", choices=DOMAINS, help="default: all three")
    parser.add_argument("--budgets", type=int, nargs="+", default=list(BUDGETS))
    parser.add_argument("--search-seeds", type=int, default=200)
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    settings = {"budgets": sorted(args.budgets), "search_seeds": args.search_seeds, "trials": args.trials,
                "seed": args.seed}  # fmt: skip
    results = [run_domain(d, tuple(settings["budgets"]), args.search_seeds, args.trials, args.seed)
               for d in (args.domain or DOMAINS)]  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "continuation.json").write_text(json.dumps({"settings": settings, "domains": results}, indent=2) + "\n")
    (out / "continuation.md").write_text(markdown(results, settings))
    print(f"wrote {out / 'continuation.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(refused_in_one_line(main))
