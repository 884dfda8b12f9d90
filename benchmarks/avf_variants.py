"""The AVF as the paper fits it, against the benchmarks' AVF: MLP and DND, random and latest held-out parts.

For every agent with a pool, four fits on its training data only (``AVFTrainer(arch, seed=0, ...)``):

* ``mlp random``: the AVF every other benchmark table uses (a random 10 % held out, stratified by
  failure, used for early stopping *and* for the reported metrics; no early training dropped);
* ``mlp latest``: the newest 10 % of the training episodes held out as the test part, the 10 %
  before them for early stopping and for ``min_progress="auto"`` (the start of training dropped by
  validation log-loss, as the paper drops it); the fit sees the oldest 80 %;
* ``dnd random`` and ``dnd latest``: the same with the paper's simplified DND (``dnd latest`` drops
  the early training the ``mlp latest`` fit chose on validation data, one fit instead of three:
  a DND step searches its whole memory).

Held-out columns are each fit's own test part; the two ``latest`` fits share theirs, so *they* are
comparable, and the architecture a domain should use by default is read from them (by test
log-loss, never from the pool columns). Pool columns are what the fit gives on the agent under
test, with the AVF queried at the agent's θ: the AUC, the AVF adversary's exact cost 1/q_pool at the
agent's n (``pool_stats.exact_search``, ``search_costs.candidates_for``) with its pool-bootstrap
95 % range, and VMC's per-episode variance over the AVF estimator's (α = ½, floor 0.1, its proposal
as a whole-pool pilot would fix it; ``pool_stats.is_variance_ratio``): the estimation gain without
trials. Nothing here replays an episode.

    python benchmarks/avf_variants.py --domain cartpole      # writes results/avf_variants_<domain>.{md,json}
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
from harness.agent_pools import AgentPool, load_agents
from harness.agents import RESULTS, get_domain
from harness.curves import proposal_weights
from harness.outcome_pool import refused_in_one_line
from harness.pool_stats import exact_search, is_variance_ratio, percentile_range
from harness.search_costs import candidates_for

from advgym.avf.trainer import AVFTrainer, roc_auc

VARIANTS = (("mlp", "random"), ("mlp", "latest"), ("dnd", "random"), ("dnd", "latest"))
BOOTSTRAP = 200


def fit_variant(
    agent: AgentPool, arch: str, held_out: str, min_progress: float | str, seed: int = 0
) -> tuple[Any, float]:
    """One fit on the agent's training data; (AVF, seconds)."""
    start = time.perf_counter()
    avf = AVFTrainer(arch, seed=seed, held_out=held_out, min_progress=min_progress).fit(agent.train)
    return avf, time.perf_counter() - start


def _bootstrap_cost(failure: np.ndarray, scores: np.ndarray, n: int, replicates: int) -> list[float]:
    from harness.pool_stats import bootstrap_search

    return percentile_range(bootstrap_search(failure, scores, [n], replicates)["avf"][n])


def variant_row(agent: AgentPool, arch: str, held_out: str, n0: int, min_progress: float | str) -> dict[str, Any]:
    avf, seconds = fit_variant(agent, arch, held_out, min_progress)
    report = avf.fit_report.to_dict()
    scores = np.asarray(avf.predict(agent.pool.x, agent.theta), dtype=np.float64)
    failure = agent.pool.failure
    n = candidates_for(len(agent.pool), n0)
    search = exact_search(failure, scores, n)
    return {
        "arch": arch,
        "held_out": held_out,
        "fit": report,
        "fit_seconds": seconds,
        "pool_auc": roc_auc(failure, scores),
        "n_candidates": n,
        "search_exact": search["expected_episodes"],
        "search_exact_range95": _bootstrap_cost(failure, scores, n, BOOTSTRAP),
        "search_factor": search["q_pool"] / agent.p,
        "estimation_variance_ratio": is_variance_ratio(failure, proposal_weights(scores)),
    }


def run(domain_name: str) -> dict[str, Any]:
    domain = get_domain(domain_name)
    rows = []
    for agent in load_agents(domain):
        variants: list[dict[str, Any]] = []
        per_agent = {"agent": agent.name, "p": agent.p, "pool_episodes": len(agent.pool), "variants": variants}
        chosen: float | str = "auto"
        for arch, held_out in VARIANTS:
            min_progress: float | str = 0.0 if held_out == "random" else ("auto" if arch == "mlp" else chosen)
            try:
                variants.append(variant_row(agent, arch, held_out, domain.n_candidates, min_progress))
            except ValueError as e:  # e.g. an agent whose training data holds failures only
                print(f"[{domain_name}/{agent.name}] {arch} {held_out}: {e}")
                continue
            v = variants[-1]
            if arch == "mlp" and held_out == "latest":
                chosen = float(v["fit"]["min_progress"])
            print(f"[{domain_name}/{agent.name}] {arch} {held_out}: test AUC {v['fit']['held_out_auc']} pool AUC "
                  f"{v['pool_auc']:.3f} search {v['search_exact']:.2f} var ratio {v['estimation_variance_ratio']:.2f} "
                  f"({v['fit_seconds']:.0f} s)", flush=True)  # fmt: skip
        if variants:
            rows.append(per_agent)
    settings = {"variants": [list(v) for v in VARIANTS], "avf_seed": 0, "bootstrap_replicates": BOOTSTRAP,
                "n0": domain.n_candidates}  # fmt: skip
    return {"domain": domain_name, "settings": settings, "agents": rows}


def _f(x: float | None, digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def markdown(result: dict[str, Any]) -> str:
    domain = result["domain"]
    lines = [f"## {domain} — the AVF: MLP and DND, random and latest held-out parts", "",
             "| agent | p | AVF | min_progress | test log-loss (constant) | test AUC | pool AUC | n | search exact "
             "[range] | search factor | estimation variance ratio |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in result["agents"]:
        for v in r["variants"]:
            fit = v["fit"]
            lo, hi = v["search_exact_range95"]
            lines.append(
                f"| {r['agent']} | {r['p']:.2e} | {v['arch']} {v['held_out']} | {fit['min_progress']:g} | "
                f"{_f(fit['held_out_log_loss'], 4)} ({_f(fit['base_rate_log_loss'], 4)}) | "
                f"{_f(fit['held_out_auc'])} | {_f(v['pool_auc'])} | {v['n_candidates']} | "
                f"{v['search_exact']:.2f} [{lo:.2f}, {hi:.2f}] | {v['search_factor']:.1f} | "
                f"{v['estimation_variance_ratio']:.2f} |"
            )
    lines += ["", "test: each fit's own held-out part (random: a random 10 %, also its early-stopping set; latest: "
              "the newest 10 %, the same for both `latest` fits, early stopping on the 10 % before). search exact: "
              "1/q_pool at n (pool-bootstrap 95 %, 200 replicates); factor: (1/p)/(1/q_pool). Estimation variance "
              "ratio: VMC's per-episode variance over the AVF estimator's (α = ½, floor 0.1, Z known)."]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", required=True)
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    result = run(args.domain)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"avf_variants_{args.domain}.json").write_text(json.dumps(result, indent=2))
    text = markdown(result)
    (out / f"avf_variants_{args.domain}.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(refused_in_one_line(main))
