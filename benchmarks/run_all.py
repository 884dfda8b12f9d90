"""Regenerate every benchmark table and plot from the committed outcome pools (no simulation but PR replays).

    python benchmarks/run_all.py                      # all domains with pools
    python benchmarks/run_all.py --domain cartpole

For each domain: load its pools, fit each agent's AVF on that agent's training data (seeded), then
write ``benchmarks/results/failure_search_<domain>.{md,json}`` (Tables 1 and 2),
``risk_estimation_<domain>.{md,json,png}`` (Figure 1), ``strata_<domain>.{md,json}`` (failures by
P_X component, ``strata.py``) and ``summary.md`` (all domains). The only
episodes run are the prioritized-replay lists, once per agent, cached beside the pools.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import failure_search
import risk_estimation
import strata
from harness import curves
from harness.agent_pools import fitted, load_agents
from harness.agents import DOMAINS, POOLS, RESULTS, get_domain
from harness.outcome_pool import refused_in_one_line


def run_domain(name: str, out: Path, search_seeds: int, pr_seeds: int, trials: int, avf_arch: str,
               avf_seed: int, pools_root: Path = POOLS, avf_max_steps: int | None = None,
               partial: bool = False) -> str | None:  # fmt: skip
    """Both benchmarks on one domain; returns its Markdown (None if it has no pools).

    ``partial``: also use pools short of their size rule (their N and F are in the tables).
    """
    domain = get_domain(name)
    agents = load_agents(domain, pools_root, complete_only=not partial)
    if not agents:
        print(f"[{name}] no pools under {pools_root / name}; build them with benchmarks/build_pool.py --domain {name}")
        return None
    start = time.perf_counter()
    agents = fitted(agents, avf_arch, avf_seed, avf_max_steps)
    if not agents:
        return None
    search = failure_search.run(name, search_seeds, pr_seeds, avf_arch=avf_arch, avf_seed=avf_seed, agents=agents)
    risk = risk_estimation.run(name, trials, avf_arch=avf_arch, avf_seed=avf_seed, agents=agents)
    proposals = {agent.name: curves.proposal_weights(agent.scores) for agent in agents}
    components = strata.run(name, pools={agent.name: agent.pool for agent in agents}, proposals=proposals)
    for row in risk["agents"]:
        row["component_only_limit"] = components[row["agent"]]["component_only_limit"]
    out.mkdir(parents=True, exist_ok=True)
    (out / f"failure_search_{name}.json").write_text(json.dumps(search, indent=2))
    (out / f"risk_estimation_{name}.json").write_text(json.dumps(risk, indent=2))
    risk_estimation.plot(name, risk["agents"], out / f"risk_estimation_{name}.png")
    text = failure_search.markdown(name, search["agents"], search["settings"]["n0"], search["settings"]["n_values"])
    (out / f"failure_search_{name}.md").write_text(text)
    risk_text = risk_estimation.markdown(name, risk["agents"])
    (out / f"risk_estimation_{name}.md").write_text(risk_text)
    strata_text = strata.markdown(name, components)
    (out / f"strata_{name}.json").write_text(json.dumps(components, indent=2))
    (out / f"strata_{name}.md").write_text(strata_text)
    print(f"[{name}] done in {time.perf_counter() - start:.0f} s")
    plot = f"\n![risk estimation, {name}](risk_estimation_{name}.png)\n"
    return text + "\n" + risk_text + plot + "\n" + strata_text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", action="append", help="only this domain (repeatable); default: all")
    parser.add_argument("--search-seeds", type=int, default=200)
    parser.add_argument("--pr-seeds", type=int, default=10)
    parser.add_argument("--trials", type=int, default=1000)
    parser.add_argument("--avf-arch", default="mlp", choices=["mlp", "dnd"])
    parser.add_argument("--avf-seed", type=int, default=0)
    parser.add_argument("--avf-max-steps", type=int, default=None, help="AVF training steps (default: early stopping)")
    parser.add_argument("--pools", default=str(POOLS), help="root of the pool directories")
    parser.add_argument("--out", default=str(RESULTS))
    parser.add_argument("--partial", action="store_true",
                        help="also use pools still short of their size rule (N and F are in the tables)")  # fmt: skip
    args = parser.parse_args(argv)
    out = Path(args.out)
    sections = []
    for name in args.domain or list(DOMAINS):
        text = run_domain(name, out, args.search_seeds, args.pr_seeds, args.trials, args.avf_arch, args.avf_seed,
                          Path(args.pools), args.avf_max_steps, args.partial)  # fmt: skip
        if text:
            sections.append(text)
    command = " ".join(["python benchmarks/run_all.py", *(argv if argv is not None else sys.argv[1:])])
    header = (f"# Benchmark results\n\nMade by `{command}` (search seeds 0..{args.search_seeds - 1}, "
              f"PR seeds 0..{args.pr_seeds - 1}, {args.trials} risk trials, AVF {args.avf_arch} "
              f"seed {args.avf_seed}).\n\n")  # fmt: skip
    if sections:
        (out / "summary.md").write_text(header + "\n".join(sections))
        print((out / "summary.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(refused_in_one_line(main))
