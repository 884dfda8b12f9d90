"""Risk estimation with AdaptiveAVFEstimator's designs on outcome pools: rows beside risk_estimation's.

For each agent (default: every domain's final agent), the episodes each design of
:class:`advgym.AdaptiveAVFEstimator` needs to a 3-approximation at 95 %, run on the pool as sampler,
evaluator and component sampler (``pool.component_sampler(pool_components.components(pool))``), with the
agent's AVF at its θ, exactly as :mod:`risk_estimation` runs the plain estimator:

* ``stratified``: stratified by P_X's components, one stage, α = ½;
* ``staged``: not stratified, two stages, α from the first (``alpha="pilot"``);
* ``stratified+staged``: both (the estimator's defaults).

A stratified or staged design is fixed for its own T, so a prefix of a run is no estimate at a
smaller T (unlike the plain estimator's ``running_p``): every T runs its own ``trials`` estimates
(seeds ``seed + t``). T walks a grid of ratio 1.25 from VMC's episodes / ``--start-ratio`` (10) — down while
P(p̂ ∉ (p/3, 3p)) < δ (until two points in a row are not), up until it is and two more points in a
row are — and the episodes to 95 % is the smallest T from which every evaluated larger T is below
δ (the curve is taken to be monotone beyond the grid's top). Its uncertainty: the 2.5-97.5 % range of that T over 200
bootstrap resamples of each T's trials. VMC's episodes and the hindsight α = ½ / 1 rows are the
committed ``risk_estimation_<domain>.json`` (1000 trials), not recomputed.

    taskset -c 0 python benchmarks/adaptive_estimation.py --domain cartpole --trials 200 --start-ratio 20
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
from harness.agent_pools import fit_avf, load_agents
from harness.agents import get_domain
from harness.curves import DELTA
from harness.designs import DESIGNS, STEP, bootstrap_range, design_row
from harness.outcome_pool import refused_in_one_line
from harness.pool_components import components
from risk_estimation import RESULTS


def run(
    domain_name: str, agent_names: list[str], trials: int, seed: int = 0, start_ratio: float = 10.0,
    designs: list[str] | None = None,
) -> dict[str, Any]:  # fmt: skip
    domain = get_domain(domain_name)
    committed = json.loads((RESULTS / f"risk_estimation_{domain_name}.json").read_text())
    reference = {a["agent"]: a for a in committed["agents"]}
    out = []
    for agent in load_agents(domain):
        if agent.name not in agent_names:
            continue
        fit_avf(agent, committed["settings"]["avf_arch"], committed["settings"]["avf_seed"])
        labels = components(agent.pool)
        ref = reference[agent.name]
        vmc = ref["vmc_episodes_to_95"]
        row: dict[str, Any] = {"agent": agent.name, "p": agent.p, "vmc_episodes_to_95": vmc,
                               "avf_episodes_to_95_by_alpha": ref["avf_episodes_to_95_by_alpha"],
                               "component_only_limit": ref.get("component_only_limit"), "designs": {}}  # fmt: skip
        for name, design in DESIGNS.items():
            if designs and name not in designs:
                continue
            start = time.perf_counter()
            r = design_row(agent, labels, design, vmc / start_ratio, trials, seed, t_cap=4 * vmc)
            r["seconds"] = time.perf_counter() - start
            row["designs"][name] = r
            print(f"[{domain_name}/{agent.name}] {name}: {r['episodes_to_95']} {r['episodes_to_95_range']} "
                  f"({r['seconds']:.0f} s)", flush=True)  # fmt: skip
        out.append(row)
    return {"domain": domain_name, "trials": trials, "seed": seed, "delta": DELTA, "step": STEP,
            "start_ratio": start_ratio, "agents": out}  # fmt: skip


def markdown(result: dict[str, Any]) -> str:
    lines = [f"## {result['domain']} — proposals that reach the limit (3-approximation at 95 %, "
             f"{result['trials']} trials per T)", "",
             "| agent | p | VMC | design | episodes to 95 % (bootstrap 95 % range) | VMC / design (range) "
             "| coverage: headline, certified | mean p̂/p | component-only limit |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for a in result["agents"]:
        vmc = a["vmc_episodes_to_95"]
        limit = "—" if a["component_only_limit"] is None else f"{a['component_only_limit']:.1f}"
        for name, r in a["designs"].items():
            need, rng = r["episodes_to_95"], r["episodes_to_95_range"]
            at = next((q for q in r["points"] if q["episodes"] == need), r["points"][-1])
            cell = f"> {r['points'][-1]['episodes']}" if need is None else str(need)
            top = r["points"][-1]["episodes"]
            span = f" ({rng[0]:.0f}-{rng[1]:.0f})" if np.isfinite(rng[1]) else f" ({rng[0]:.0f}->{top})"
            ratio = "—" if need is None else f"{vmc / need:.1f}"
            ratio_span = (
                f" ({vmc / rng[1]:.1f}-{vmc / rng[0]:.1f})"
                if np.isfinite(rng[1])
                else f" (<{vmc / top:.1f}-{vmc / rng[0]:.1f})"
            )
            lines.append(f"| {a['agent']} | {a['p']:.2e} | {vmc} | {name} | {cell}{span} | {ratio}{ratio_span} | "
                         f"{at['coverage']:.1%}, {at['certified_coverage']:.1%} | "
                         f"{at['mean_p_hat_over_p']:.2f} ± {at['se_p_hat_over_p']:.2f} | {limit} |")  # fmt: skip
        for alpha in ("0.5", "1.0"):
            n = a["avf_episodes_to_95_by_alpha"].get(alpha)
            if n:
                what = "α = ½, as committed" if alpha == "0.5" else "α = 1, the best α in hindsight"
                lines.append(f"| {a['agent']} | {a['p']:.2e} | {vmc} | reference: plain AVF estimator, {what} "
                             f"| {n} | {vmc / n:.1f} | | | {limit} |")  # fmt: skip
    lines += ["", "Designs: `advgym.AdaptiveAVFEstimator` (see `benchmarks/adaptive_estimation.py`). VMC and the "
              "reference rows: `risk_estimation_<domain>.json` (1000 trials; α = 1 is the best of the α table in "
              "hindsight, chosen on the pool). Coverage and p̂/p at the design's episodes to 95 %."]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", required=True)
    parser.add_argument("--agent", action="append", help="agent name (repeatable); default: s0-final")
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--design", action="append", choices=list(DESIGNS), help="only this design (repeatable)")
    parser.add_argument("--start-ratio", type=float, default=10.0, help="the walk starts at VMC's episodes / this")
    parser.add_argument("--out", default=str(RESULTS))
    parser.add_argument("--render", metavar="JSON", help="re-read a result file (ranges recomputed) instead of running")
    args = parser.parse_args(argv)
    if args.render:
        result = json.loads(Path(args.render).read_text())
        for a in result["agents"]:
            for r in a["designs"].values():
                r["episodes_to_95_range"] = bootstrap_range(r["points"], result["trials"], result["seed"])
    else:
        result = run(args.domain, args.agent or ["s0-final"], args.trials, args.seed, args.start_ratio, args.design)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"adaptive_estimation_{args.domain}.json").write_text(json.dumps(result, indent=2))
    text = markdown(result)
    (out / f"adaptive_estimation_{args.domain}.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(refused_in_one_line(main))
