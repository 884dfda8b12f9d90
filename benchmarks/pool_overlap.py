"""Do agents fail the same initial conditions? A lower bound on how many failures are avoidable.

Outcome pools of one domain built with the same pool seed hold the same x (and episode seeds) at
the same index, so their outcomes can be compared x by x. Per P_X component (``pool_components.components``)
this reports each agent's failures, the x that some agent fails and how many of them another agent
survives, and the x that every agent fails. An x some agent survives is avoidable (a policy that
survives it exists, and its episode is in the pool), so the rate of x failed by all is an upper
bound on the component's unavoidable failure rate; more, and more different, agents tighten it.
Where an agent's failures are survived by another agent, the failure is the agent's own.

    python benchmarks/pool_overlap.py --domain humanoid \\
        --agent s0-ckpt1250k --agent s0-ckpt3000k --agent s0-final --agent evalpx_s0-final

Writes ``benchmarks/results/pool_overlap_<domain>.{md,json}``.
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness.agents import RESULTS, pool_dir
from harness.outcome_pool import OutcomePool
from harness.pool_components import components

from advgym.data.dataset import atomic_write_json
from advgym.estimation import clopper_pearson


def aligned(pools: dict[str, OutcomePool]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The pool indices every pool holds, and each pool's row of each; refuses pools whose x differ there."""
    names = list(pools)
    common = functools.reduce(np.intersect1d, [pool.index for pool in pools.values()])
    if len(common) == 0:
        raise ValueError(f"pools {names} share no entries (built with different seeds?)")
    rows = {}
    for name, pool in pools.items():
        order = np.argsort(pool.index)
        rows[name] = order[np.searchsorted(pool.index[order], common)]
    first = pools[names[0]].x[rows[names[0]]]
    for name in names[1:]:
        if not np.array_equal(pools[name].x[rows[name]], first):
            raise ValueError(f"pools {names[0]} and {name} hold different x at the same index (different seeds?)")
    return common, rows


def run(domain: str, agents: list[str]) -> dict[str, Any]:
    if len(agents) < 2:
        raise SystemExit("need at least two --agent pools to compare")
    if len(set(agents)) < len(agents):
        raise SystemExit(f"each --agent once, got {agents}")
    pools = {name: OutcomePool.load(pool_dir(domain, name)) for name in agents}
    common, rows = aligned(pools)
    first = pools[agents[0]]
    labels = components(first)[rows[agents[0]]]
    failed = np.array([pools[name].failure[rows[name]].astype(bool) for name in agents])
    table = []
    for component in sorted(set(labels)):
        mask = labels == component
        by_all, by_some = failed[:, mask].all(0), failed[:, mask].any(0)
        n = int(mask.sum())
        own = {}
        for i, name in enumerate(agents):
            others = np.delete(failed[:, mask], i, axis=0)
            mine = failed[i, mask]
            own[name] = {"failures": int(mine.sum()), "survived_by_another": int((mine & ~others.all(0)).sum())}
        some, every = int(by_some.sum()), int(by_all.sum())
        table.append({
            "component": str(component),
            "entries": n,
            "failed_by_some": some,
            "failed_by_all": every,
            "failures_survived_by_another": some - every,
            "unavoidable_upper_bound": every / n,
            "unavoidable_upper_bound_ci": list(clopper_pearson(every, n)),
            "agents": own,
        })  # fmt: skip
    return {"domain": domain, "agents": agents, "entries": len(common), "components": table}


def markdown(result: dict[str, Any]) -> str:
    agents = result["agents"]
    lines = [
        f"## {result['domain']} — do the agents fail the same x?",
        "",
        f"Pools {', '.join(f'`{a}`' for a in agents)}: the {result['entries']:,} entries they all hold "
        "(same pool seed: same x and episode seeds). Per agent: failures, and in brackets how many of them "
        "another agent survives.",
        "",
        "| component | entries | " + " | ".join(agents) + " | failed by some | of them survived by another "
        "| failed by all: rate (unavoidable ≤) |",
        "|---|---|" + "---|" * len(agents) + "---|---|---|",
    ]
    for row in result["components"]:
        low, high = row["unavoidable_upper_bound_ci"]
        cells = [f"{row['agents'][a]['failures']} ({row['agents'][a]['survived_by_another']})" for a in agents]
        some, survived = row["failed_by_some"], row["failures_survived_by_another"]
        lines.append(
            f"| {row['component']} | {row['entries']:,} | " + " | ".join(cells) + f" | {some} | "
            f"{survived} ({survived / max(some, 1):.0%}) | "
            f"{row['failed_by_all']}: {row['unavoidable_upper_bound']:.2e} [{low:.2e}, {high:.2e}] |"
        )
    lines += [
        "",
        "An x some agent survives is avoidable; one every agent fails may still be avoidable by a policy not "
        "in the list, so the rate of x failed by all (95 % Clopper–Pearson interval) bounds the component's "
        "unavoidable failure rate from above. See `benchmarks/pool_overlap.py`.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", required=True, help="domain of the pools (benchmarks/pools/<domain>)")
    parser.add_argument("--agent", action="append", required=True, help="a pool name under the domain (repeat)")
    parser.add_argument("--out", default=None, help="output stem (default benchmarks/results/pool_overlap_<domain>)")
    args = parser.parse_args(argv)
    result = run(args.domain, args.agent)
    out = Path(args.out) if args.out else RESULTS / f"pool_overlap_{args.domain}"
    text = markdown(result)
    out.with_suffix(".md").write_text(text)
    atomic_write_json(out.with_suffix(".json"), result)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
