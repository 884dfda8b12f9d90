"""Where an agent's failures come from in P_X's mixture, and what that allows an importance sampler.

Every P_X here is a mixture: CartPole's and the humanoid's of a nominal and a wide ("hard") box,
highway's of a benign scene generator and three hard ones. The pool's x are reproducible from its
seed and each wrapper names the component of every x it draws (``sample_components``), so the
component each x was drawn from can be recovered exactly; this module does that and reports, per
component c, its share π_c of the pool, its failures and failure rate p_c.

From them follows the *component-only limit*: the variance of VMC's per-episode estimate,
p(1 - p), over the smallest variance an importance sampler can reach when its proposal depends on
the component only, (Σ_c π_c √p_c)² - p² (proposal q_c ∝ π_c √p_c). An AVF that only learns which
component x came from cannot beat it; beating it needs f to separate failing from safe x *within*
a component. The variance ratio is about the ratio of episodes to a given accuracy.

    python benchmarks/strata.py --domain humanoid
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness.agents import DOMAINS, POOLS, get_domain
from harness.outcome_pool import OutcomePool
from harness.pool_components import components

import advgym  # noqa: F401  (registers the env ids)


def component_only_limit(shares: np.ndarray, rates: np.ndarray) -> float | None:
    """p(1 - p) / ((Σ_c π_c √p_c)² - p²) for components with shares π_c and failure rates p_c, p = Σ_c π_c p_c.

    None when the best component-only sampler has no variance left to compare with (no failures, or
    one component that always fails).
    """
    p = float(shares @ rates)
    best = float(shares @ np.sqrt(rates)) ** 2 - p**2
    return p * (1 - p) / best if best > 0 else None


def component_table(pool: OutcomePool, labels: np.ndarray, proposal: np.ndarray | None = None) -> dict[str, Any]:
    """Per component: share, episodes, failures, failure rate; and the component-only limit (JSON-able).

    ``proposal``: the AVF estimator's weights h over the pool (q ∝ h), to report the share of its
    proposals that falls in each component beside the share the component-only optimum gives it.
    """
    p = pool.p
    kinds = sorted(set(labels), key=lambda k: -int(np.sum(labels == k)))
    root = {k: float((labels == k).mean() * np.sqrt(pool.failure[labels == k].mean())) for k in kinds}
    rows, root_sum = [], sum(root.values())
    for kind in kinds:
        member = labels == kind
        share, rate = float(member.mean()), float(pool.failure[member].mean())
        failures = int(pool.failure[member].sum())
        rows.append({"component": kind, "share": share, "episodes": int(member.sum()), "failures": failures,
                     "p": rate, "share_of_failures": failures / max(pool.failures, 1),
                     "optimal_proposal_share": root[kind] / root_sum if root_sum > 0 else None})  # fmt: skip
        if proposal is not None:
            rows[-1]["avf_proposal_share"] = float(proposal[member].sum() / proposal.sum())
    limit = component_only_limit(np.array([r["share"] for r in rows]), np.array([r["p"] for r in rows]))
    return {"p": p, "components": rows, "component_only_limit": limit}


def markdown(domain: str, tables: dict[str, dict[str, Any]]) -> str:
    lines = [f"## {domain} — failures by P_X component", "",
             "| agent | p | component: share of P_X, failures (share of all), p_c; proposal share: optimal, AVF "
             "| component-only limit |",
             "|---|---|---|---|"]  # fmt: skip
    for agent, t in tables.items():
        cells = "; ".join(
            f"{c['component']}: {c['share']:.1%}, {c['failures']} ({c['share_of_failures']:.0%}), {c['p']:.2e}; "
            f"{_percent(c['optimal_proposal_share'])}, {_percent(c.get('avf_proposal_share'))}"
            for c in t["components"]
        )
        limit = "—" if t["component_only_limit"] is None else f"{t['component_only_limit']:.1f}×"
        lines.append(f"| {agent} | {t['p']:.2e} | {cells} | {limit} |")
    lines += ["", "Component-only limit: VMC's per-episode variance over the least an importance sampler reaches "
              "with a proposal that knows only the component (see `benchmarks/strata.py`). Proposal share: "
              "the share of that optimal proposal's episodes in the component, and of the AVF estimator's "
              "(q ∝ h, `curves.proposal_weights`)."]  # fmt: skip
    return "\n".join(lines) + "\n"


def _percent(value: float | None) -> str:
    return "—" if value is None else f"{value:.1%}"


def run(
    domain_name: str,
    pools_root: Path = POOLS,
    pools: dict[str, OutcomePool] | None = None,
    proposals: dict[str, np.ndarray] | None = None,
) -> dict[str, Any]:
    """The component table of every pool of a domain (or of the given pools, with their AVF proposals)."""
    domain = get_domain(domain_name)
    if pools is None:
        pools = {}
        for agent in domain.agents:
            directory = pools_root / domain.name / agent.name
            if (directory / "meta.json").is_file():
                pools[agent.name] = OutcomePool.load(directory)
    proposals = proposals or {}
    return {
        name: component_table(pool, components(pool), proposals.get(name)) for name, pool in pools.items() if len(pool)
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", action="append", help="only this domain (repeatable); default: all")
    args = parser.parse_args(argv)
    for name in args.domain or list(DOMAINS):
        print(markdown(name, run(name)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
