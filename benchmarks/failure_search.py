"""Failure search on outcome pools: the paper's Table 1 (and Table 2, sensitivity to n), by lookup.

For each agent with a pool (P_X := uniform over the pool, p = its failure fraction):

* VMC: the expected episodes to the first failure are 1/p (the paper's convention; drawing the pool
  without replacement gives (N + 1)/(F + 1), also reported).
* Prioritized replay (PR): its list is the agent's *own* training failures (episodes recorded up to
  the agent's checkpoint), least noise first, newest first. Those x are not in the pool, so the list
  is run for real (each search seed's episode seeds), once, and cached beside the pool
  (``replay.npz``); when the list is used up, the search falls back to VMC on the pool.
* AVF adversary (Algorithm 2): an AVF fitted on the agent's training data only, queried at
  θ = (the agent's progress, noise 0); each step draws ``n`` candidates from the pool entries not
  yet run in this search and runs the one with the highest f.

PR and AVF costs are averaged over many search seeds. The acceleration factor is VMC / AVF; it is
bounded by 1/p (an adversary cannot do better than 1 episode), so it is reported beside 1/p.

Beside the simulated AVF cost: its exact value on the pool for with-replacement candidate draws,
1/q_pool (``pool_stats.exact_search``), and pool-bootstrap 95 % ranges for it, for VMC's 1/p and for
the factor (``pool_stats.search_summary``, 1000 replicates): the search seeds' ± s.e. only says how
well the simulation knows the cost *on this pool*, not how well the pool knows the agent's.

Candidates: a search that draws n candidates per episode from a pool of N is only Algorithm 2 on
P_X while the argmax is shared by many entries (≈ 2N/n of them, ``effective_entries``); as n
approaches N every step is the pool's global argmax of f and a handful of entries decide the cost.
So an agent's table uses n = min(n0, ⌊N/100⌋) (flagged where smaller than n0), and a Table 2 cell
uses only the agents whose pool holds ≥ 100·n entries.
Wall-clock: episodes × the measured seconds per episode of the library policy on the domain (the
median over the domain's pools of ``seconds_per_episode`` in ``meta.json``), plus, for the AVF, its
fitting and candidate scoring time. Table 2 (n0/10 and 10·n0) uses the first 50 search seeds.

    python benchmarks/failure_search.py --domain cartpole
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness.agent_pools import AgentPool, fit_report, fitted, load_agents
from harness.agents import RESULTS, get_domain
from harness.outcome_pool import refused_in_one_line
from harness.pool_stats import BOOTSTRAP_REPLICATES, search_summary
from harness.search_costs import MIN_POOL_PER_CANDIDATE, avf_search_cost, candidates_for, pool_search, replay_outcomes

from advgym.search.adversaries import VMCAdversary


def agent_row(
    agent: AgentPool,
    env_id: str,
    n0: int,
    search_seeds: int,
    pr_seeds: int,
    ns: tuple[int, ...],
    table2_seeds: int = 50,
    seconds_per_episode: float | None = None,
    bootstrap_replicates: int = BOOTSTRAP_REPLICATES,
) -> dict[str, Any]:
    """Every failure-search number for one agent (n = :func:`candidates_for` its pool; Table 2 where N ≥ 100 n)."""
    pool = agent.pool
    n_pool, f_pool = len(pool), pool.failures
    seeds = list(range(search_seeds))
    vmc_check = np.mean([pool_search(VMCAdversary(), agent, s).episodes for s in seeds])
    adversary, outcomes = replay_outcomes(agent, list(range(pr_seeds)), env_id)
    pr = [pool_search(adversary, agent, s, extra=outcomes[s]).episodes for s in range(pr_seeds)]
    hits = outcomes.any(axis=1)
    n_agent = candidates_for(n_pool, n0)
    # Table 2 cells only where the pool holds >= 100 n entries; the agent's own n with every search seed.
    table2 = [n for n in ns if n != n_agent and n_pool >= MIN_POOL_PER_CANDIDATE * n]
    avf = {n: avf_search_cost(agent, n, seeds if n == n_agent else seeds[:table2_seeds])
           for n in sorted({n_agent, *table2})}  # fmt: skip
    assert agent.scores is not None
    exact = search_summary(pool.failure, agent.scores, sorted(avf), replicates=bootstrap_replicates)
    s_ep = agent.seconds_per_episode if seconds_per_episode is None else seconds_per_episode
    predict_seconds = agent.score_seconds / n_pool  # AVF cost per candidate scored
    avf_cost = avf[n_agent]["mean_episodes"]
    return {
        "agent": agent.name,
        "policy": agent.info["policy"],
        "progress": agent.info["progress"],
        "pool_episodes": n_pool,
        "pool_failures": f_pool,
        "p": pool.p,
        "vmc_episodes": 1.0 / pool.p,
        "vmc_range95": exact["vmc"]["range95"],
        "vmc_pool_without_replacement": (n_pool + 1) / (f_pool + 1),
        "vmc_pool_replayed": float(vmc_check),
        "pr_episodes": float(np.mean(pr)),
        "pr_list_length": len(adversary.replay_list),
        "pr_list_found_failure_fraction": float(hits.mean()),
        "pr_seeds": pr_seeds,
        "n_candidates": n_agent,
        "n_candidates_capped": n_agent < n0,
        "avf": {str(n): v for n, v in avf.items()},
        "avf_exact": exact,
        "avf_episodes": avf_cost,
        "acceleration": (1.0 / pool.p) / avf_cost,
        "acceleration_bound": 1.0 / pool.p,
        "acceleration_over_bound": 1.0 / avf_cost,
        "avf_fit": fit_report(agent),
        "train_episodes": len(agent.train),
        "train_failures": int(agent.train.failure.sum()),
        "seconds_per_episode": s_ep,
        "wall_clock_s": {
            "vmc": s_ep / pool.p,
            "pr": s_ep * float(np.mean(pr)),
            "avf_search": s_ep * avf_cost + predict_seconds * n_agent * avf_cost,
            "avf_fit": agent.fit_seconds,
            "avf_total": agent.fit_seconds + s_ep * avf_cost + predict_seconds * n_agent * avf_cost,
        },
    }


def _mmm(values: list[float]) -> str:
    """min/median/max, the paper's cell format."""
    if not values:
        return "—"
    v = np.asarray(values, dtype=float)
    return "/".join(_fmt(x) for x in (v.min(), float(np.median(v)), v.max()))


def _fmt(x: float) -> str:
    if x >= 10_000:
        return f"{x / 1000:.0f}K"
    if x >= 100:
        return f"{x:.0f}"
    if x >= 10:
        return f"{x:.1f}"
    return f"{x:.2f}"


def _range(r: list[float] | None) -> str:
    return "—" if r is None else f"[{_fmt(r[0])}, {_fmt(r[1])}]"


def markdown(domain: str, rows: list[dict[str, Any]], n0: int, ns: list[int] | None = None) -> str:
    """Table 1 and Table 2 for one domain, then the per-agent detail with p beside every factor.

    ``ns``: Table 2's n (default: every n a row has); a cell aggregates the agents whose pool holds
    ≥ 100·n entries (those are the only ones simulated there), and says how many when not all.
    """
    if not rows:
        return f"## {domain}: no pools yet\n"
    ps = [r["p"] for r in rows]
    p_cell = "/".join(f"{x:.2g}" for x in (min(ps), float(np.median(ps)), max(ps)))
    exact = [r["avf_exact"]["avf"][str(r["n_candidates"])] for r in rows]
    capped = [r for r in rows if r["n_candidates"] < n0]
    n_note = f"; n = min(n0, N/100) per agent, smaller for {len(capped)} of {len(rows)}" if capped else ""
    lines = [f"## {domain} — failure search ({len(rows)} agents, AVF n0 = {n0}{n_note})", "",
             "| Domain | AVF cost | AVF exact | VMC cost | PR cost | Acceleration factor | factor (exact) "
             "| p (min/median/max) |",
             "|---|---|---|---|---|---|---|---|",
             f"| {domain} | {_mmm([r['avf_episodes'] for r in rows])} | "
             f"{_mmm([e['expected_episodes'] for e in exact])} | {_mmm([r['vmc_episodes'] for r in rows])} | "
             f"{_mmm([r['pr_episodes'] for r in rows])} | {_mmm([r['acceleration'] for r in rows])} | "
             f"{_mmm([e['factor'] for e in exact])} | {p_cell} |",
             "", "Costs are expected episodes to the first failure (min/median/max over agents): AVF cost simulated "
             "(without replacement, mean over search seeds), AVF exact = 1/q_pool for with-replacement candidate "
             "draws (`pool_stats.py`).", ""]  # fmt: skip
    ns = sorted({int(n) for r in rows for n in r["avf"]}) if ns is None else sorted(int(n) for n in ns)
    if len(ns) > 1:
        header = " | ".join(f"n={n} cost | n={n} speedup" for n in ns)
        lines += ["Table 2 (sensitivity to n; speedup: the agent's Table 1 cost over the cost at n; only agents "
                  "whose pool holds ≥ 100·n entries):", "", f"| Domain | {header} |",
                  "|---|" + "---|" * (2 * len(ns)), ""]  # fmt: skip
        cells = []
        for n in ns:
            have = [r for r in rows if str(n) in r["avf"] and r["pool_episodes"] >= MIN_POOL_PER_CANDIDATE * n]
            if not have:
                cells += ["— (no pool ≥ 100·n)", "—"]
                continue
            some = "" if len(have) == len(rows) else f" ({len(have)} of {len(rows)})"
            costs = [r["avf"][str(n)]["mean_episodes"] for r in have]
            cells.append(_mmm(costs) + some)
            cells.append(_mmm([r["avf_episodes"] / c for r, c in zip(have, costs, strict=True)]))
        lines[-1] = f"| {domain} | " + " | ".join(cells) + " |"
        lines += [""]
    lines += ["Per agent (ranges: pool-bootstrap 95 %, 1000 replicates):", "",
              "| agent | progress | pool N | F | p | VMC 1/p [range] | PR (list hits) | n | AVF simulated (± s.e.) | "
              "AVF exact [range] | entries deciding | factor | factor exact [range] | bound 1/p | factor / bound | "
              "AVF pool AUC | train eps (fail) | wall VMC | wall AVF incl. fit |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r, e in zip(rows, exact, strict=True):
        a, w = r["avf"][str(r["n_candidates"])], r["wall_clock_s"]
        auc = r["avf_fit"].get("pool_auc")
        n_cell = f"{r['n_candidates']}" + ("†" if r["n_candidates"] < n0 else "")
        lines.append(
            f"| {r['agent']} | {r['progress']:.2f} | {r['pool_episodes']} | {r['pool_failures']} | {r['p']:.2e} | "
            f"{r['vmc_episodes']:.0f} {_range(r['vmc_range95'])} | "
            f"{r['pr_episodes']:.0f} ({r['pr_list_found_failure_fraction']:.0%}) | {n_cell} | "
            f"{a['mean_episodes']:.1f} ± {a['std_error']:.1f} | "
            f"{_fmt(e['expected_episodes'])} {_range(e['range95'])} | "
            f"{e['effective_entries']:.0f} | {r['acceleration']:.1f} | {_fmt(e['factor'])} "
            f"{_range(e['factor_range95'])} | {r['acceleration_bound']:.0f} | "
            f"{r['acceleration_over_bound']:.2f} | {'—' if auc is None else f'{auc:.3f}'} | "
            f"{r['train_episodes']} ({r['train_failures']}) | {_duration(w['vmc'])} | {_duration(w['avf_total'])} |"
        )
    if capped:
        lines += ["", f"† n below n0 = {n0}: the pool holds fewer than 100·n0 entries (`candidates_for`)."]
    lines += ["", "Entries deciding: 1/Σ w_i² over the per-entry probabilities w_i that an episode's argmax is "
              "entry i (≈ 2N/n). The factor's range is the bootstrap distribution of (1/p*)/(1/q*), p and q "
              "recomputed on the same redrawn pool."]  # fmt: skip
    return "\n".join(lines) + "\n"


def _duration(seconds: float) -> str:
    if seconds >= 3600:
        return f"{seconds / 3600:.1f} h"
    if seconds >= 60:
        return f"{seconds / 60:.1f} min"
    return f"{seconds:.1f} s"


def run(domain_name: str, search_seeds: int = 200, pr_seeds: int = 10, n_factors: tuple[float, ...] = (0.1, 1, 10),
        avf_arch: str = "mlp", avf_seed: int = 0, pools_root: Path | None = None,
        agents: list[AgentPool] | None = None) -> dict[str, Any]:  # fmt: skip
    """Failure search on every pool of a domain; returns the JSON-able result (rows + settings)."""
    domain = get_domain(domain_name)
    if agents is None:
        agents = load_agents(domain) if pools_root is None else load_agents(domain, pools_root)
    ns = tuple(max(1, round(domain.n_candidates * f)) for f in n_factors)
    # One cost per episode for the domain: the median of the agents' measurements (each taken on a
    # shared machine whose load varied several-fold while the pools were built).
    s_ep = float(np.nanmedian([a.seconds_per_episode for a in agents])) if agents else float("nan")
    rows = []
    for agent in fitted(agents, avf_arch, avf_seed):
        rows.append(agent_row(agent, domain.env_id, domain.n_candidates, search_seeds, pr_seeds, ns,
                              seconds_per_episode=s_ep))  # fmt: skip
        r = rows[-1]
        print(f"[{domain_name}/{agent.name}] p={r['p']:.2e} VMC {r['vmc_episodes']:.0f} PR {r['pr_episodes']:.0f} "
              f"AVF {r['avf_episodes']:.1f}", flush=True)  # fmt: skip
    settings = {"search_seeds": list(range(search_seeds)), "pr_seeds": list(range(pr_seeds)),
                "n0": domain.n_candidates, "n_values": list(ns), "avf_arch": avf_arch, "avf_seed": avf_seed,
                "pool_seed": domain.pool_seed}  # fmt: skip
    return {"domain": domain_name, "env_id": domain.env_id, "settings": settings, "agents": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", required=True)
    parser.add_argument("--search-seeds", type=int, default=200, help="AVF/VMC searches per agent (seeds 0..S-1)")
    parser.add_argument("--pr-seeds", type=int, default=10, help="PR searches per agent (replay list run for real)")
    parser.add_argument("--avf-arch", default="mlp", choices=["mlp", "dnd"])
    parser.add_argument("--avf-seed", type=int, default=0)
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    result = run(args.domain, args.search_seeds, args.pr_seeds, avf_arch=args.avf_arch, avf_seed=args.avf_seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"failure_search_{args.domain}.json").write_text(json.dumps(result, indent=2))
    text = markdown(args.domain, result["agents"], result["settings"]["n0"], result["settings"]["n_values"])
    (out / f"failure_search_{args.domain}.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(refused_in_one_line(main))
