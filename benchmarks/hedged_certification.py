"""Certify p < p₀ or p > p₀: episodes to a decision for VMC, the AVF alone and the hedged run, and the error rate.

On each committed agent's pool (P_X := uniform over the pool, p exact), ``--trials`` independent
runs of each method, with the same trial seeds (20_000 + t) as ``benchmarks/anytime.py``:

* ``vmc``: VMC's anytime run (:mod:`advgym.estimation.anytime`), its episodes
  :func:`advgym.estimation.anytime.vmc_items`;
* ``avf``: the AVF estimator's anytime run alone (the AVF fitted on the agent's training data);
* ``hedged``: :func:`advgym.estimation.anytime.decide_runs`, :func:`~advgym.estimation.anytime.run_hedged`'s
  rule, on the *same* VMC and AVF episode streams as the two above (so a trial's hedged run and VMC
  run share their VMC episodes): one confidence sequence
  (:class:`advgym.estimation.anytime.hedged.HedgedSequence`), its source chosen before each batch by
  :func:`advgym.estimation.anytime.hedged.next_source` (VMC while the data point to p < p₀, the faster
  source while they point above).

Thresholds p₀ = 3p and 10p (the right answer is "p < p₀"), p/3 and p/10 ("p > p₀"), and the
absolute ``--p0`` values (CartPole final's 1e-3 by default). Each cell: the median episodes to the
decision with a bootstrap 95 % range of the median (2000 resamples), the share of wrong decisions
(≤ 5 % for a valid 95 % sequence; its binomial s.d. at 200 trials is ≤ 1.5 points), and, for the
hedged run, the share of trials in which it needed more episodes than VMC on the same seed.

    python benchmarks/hedged_certification.py --domain cartpole --agent s0-final --trials 200 --cap-factor 20
    python benchmarks/hedged_certification.py --domain highway --agent s0-final --trials 200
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
from harness.agent_pools import AgentPool, fit_avf, load_agents
from harness.agents import RESULTS, get_domain
from harness.outcome_pool import refused_in_one_line
from harness.sequences import SEED, trial_sequences

from advgym.estimation import AVFEstimator
from advgym.estimation.anytime import bounds_path, check_schedule, decide_runs, hedged_scale

RELATIVE = {"p0=3p": 3.0, "p0=10p": 10.0, "p0=p/3": 1 / 3, "p0=p/10": 1 / 10}
CHUNK = 25
"""Trials simulated together (memory: 2 × CHUNK × cap floats)."""
BOOTSTRAP = 2000


def path_stops(y: np.ndarray, lows: np.ndarray, highs: np.ndarray, split: float, times: np.ndarray,
               p0: float) -> dict[str, Any]:  # fmt: skip
    """The library's single-source sequence (VMC's or the AVF's) on R trials: per trial the stop and decision."""
    path = bounds_path(y, times, split=split)
    low, high = lows[:, None] * path[:, :, 0], np.minimum(1.0, highs[:, None] * path[:, :, 1])
    hit = (high < p0) | (low > p0)
    anyhit = hit.any(axis=1)
    j = np.where(anyhit, np.argmax(hit, axis=1), len(times) - 1)
    rows = np.arange(len(y))
    decision = np.where(~anyhit, "undecided", np.where(high[rows, j] < p0, "p < p0", "p > p0"))
    return {"episodes": np.where(anyhit, times[j], times[-1] + 1), "decision": decision.astype(object)}


def median_range(x: np.ndarray, rng: np.random.Generator) -> tuple[float, float, float]:
    """The median and a bootstrap 95 % percentile range of it."""
    boot = np.median(rng.choice(x, size=(BOOTSTRAP, len(x)), replace=True), axis=1)
    return float(np.median(x)), float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))


def agent_rows(agent: AgentPool, trials: int, cap_factor: float, absolute: list[float]) -> list[dict[str, Any]]:
    p = agent.p
    cap = int(np.ceil(cap_factor / p))
    times = check_schedule(cap)
    thresholds = {name: f * p for name, f in RELATIVE.items()} | {f"p0={a:g}": a for a in absolute}
    thresholds = {k: v for k, v in thresholds.items() if 0 < v < 1}
    parts: dict[tuple[str, str], dict[str, list[np.ndarray]]] = {}
    start = time.perf_counter()
    for first in range(0, trials, CHUNK):
        seeds = range(SEED + first, SEED + min(first + CHUNK, trials))
        vmc = [trial_sequences(agent, "vmc", cap, s) for s in seeds]
        y_vmc = np.stack([v[0] for v in vmc])
        y_avf, scales, avf_lo, avf_hi = [], [], [], []
        for s in seeds:
            estimator = AVFEstimator(None)
            assert agent.scores is not None
            plan = estimator.anytime_plan(agent.pool.sample, agent.pool.scorer(agent.scores), cap, s)
            c = agent.pool.evaluate(plan.initial_conditions[:], plan.initial_conditions[:])
            y_avf.append(c * (plan.proposal.min_acceptance / plan.acceptance[:]))
            scales.append(hedged_scale(plan, estimator.confidence))
            _, lo, hi, split_avf = trial_sequences_scale(plan, estimator.confidence)
            avf_lo.append(lo)
            avf_hi.append(hi)
        y_avf_arr = np.stack(y_avf)
        for name, p0 in thresholds.items():
            results = {
                "vmc": path_stops(y_vmc, np.ones(len(y_vmc)), np.ones(len(y_vmc)), 1.0, times, p0),
                "avf": path_stops(y_avf_arr, np.array(avf_lo), np.array(avf_hi), split_avf, times, p0),
                "hedged": decide_runs(
                    y_vmc,
                    y_avf_arr,
                    np.array([s.low for s in scales]),
                    np.array([s.high for s in scales]),
                    times,
                    p0,
                    split=scales[0].split,
                ),
            }
            for method, r in results.items():
                for key, v in r.items():
                    if key in ("low", "high"):
                        continue
                    parts.setdefault((name, method), {}).setdefault(key, []).append(np.asarray(v))
        print(f"[{agent.domain}/{agent.name}] trials {first}..{first + len(seeds) - 1}: "
              f"{time.perf_counter() - start:.0f} s", flush=True)  # fmt: skip
    rng = np.random.default_rng(0)
    rows = []
    for name, p0 in thresholds.items():
        truth = "p < p0" if p < p0 else "p > p0"
        vmc_episodes = np.concatenate(parts[name, "vmc"]["episodes"])
        for method in ("vmc", "avf", "hedged"):
            r = {k: np.concatenate(v) for k, v in parts[name, method].items()}
            med, lo, hi = median_range(r["episodes"].astype(np.float64), rng)
            decided = r["decision"] != "undecided"
            row = {"domain": agent.domain, "agent": agent.name, "p": p, "rule": name, "p0": p0, "truth": truth,
                   "method": method, "trials": trials, "cap": cap, "median_episodes": med,
                   "median_episodes_range": [lo, hi], "wrong": float(np.mean(decided & (r["decision"] != truth))),
                   "undecided": float(np.mean(~decided))}  # fmt: skip
            if method == "hedged":
                row["more_than_vmc"] = float(np.mean(r["episodes"] > vmc_episodes))
                row["fewer_than_vmc"] = float(np.mean(r["episodes"] < vmc_episodes))
                total = np.maximum(1, r["vmc_episodes"] + r["avf_episodes"])
                row["median_avf_share"] = float(np.median(r["avf_episodes"] / total))
            rows.append(row)
    return rows


def trial_sequences_scale(plan: Any, confidence: float) -> tuple[None, float, float, float]:
    """The AVF-alone sequence's scale (as ``benchmarks/anytime.py`` uses it)."""
    from advgym.estimation.anytime import avf_scale

    s = avf_scale(plan, confidence)
    return None, s.low, s.high, s.split


def markdown(rows: list[dict[str, Any]]) -> str:
    trials = sorted({r["trials"] for r in rows})
    lines = [
        f"## Certifying p < p₀ or p > p₀: VMC, the AVF alone, and the hedged run ({'/'.join(map(str, trials))} "
        "trials)", "",
        "Each cell: median episodes to the decision [bootstrap 95 % range of the median]; `wrong`: the share of "
        "trials that decided the wrong side (a valid 95 % sequence keeps it ≤ 5 %); for the hedged run, the share of "
        "trials that needed more / fewer episodes than VMC on the same seed, and its median share of AVF episodes. "
        "`>cap`: the median is beyond the cap.", "",
        "| domain | agent | p | p₀ | truth | VMC | AVF alone | hedged | wrong (VMC / AVF / hedged) | hedged > VMC "
        "| hedged < VMC | AVF share |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    keys = sorted({(r["domain"], r["agent"], r["rule"]) for r in rows})
    for domain, agent, rule in keys:
        pick = {r["method"]: r for r in rows if (r["domain"], r["agent"], r["rule"]) == (domain, agent, rule)}
        cells = []
        for method in ("vmc", "avf", "hedged"):
            r = pick[method]
            lo, hi = r["median_episodes_range"]
            cells.append(
                ">cap" if r["median_episodes"] > r["cap"] else f"{r['median_episodes']:.0f} [{lo:.0f}, {hi:.0f}]"
            )
        h, v = pick["hedged"], pick["vmc"]
        wrong = " / ".join(f"{100 * pick[m]['wrong']:.1f} %" for m in ("vmc", "avf", "hedged"))
        lines.append(f"| {domain} | {agent} | {v['p']:.2e} | {v['p0']:.3g} | {v['truth']} | " + " | ".join(cells)
                     + f" | {wrong} | {100 * h['more_than_vmc']:.1f} % | {100 * h['fewer_than_vmc']:.1f} % | "
                     f"{100 * h['median_avf_share']:.1f} % |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", action="append", help="cartpole, highway or humanoid (default: all)")
    parser.add_argument("--agent", action="append", help="only these agents (names as in harness/agents.py)")
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--cap-factor", type=float, default=60.0, help="each run's cap, in units of 1/p")
    parser.add_argument("--p0", type=float, action="append", help="absolute thresholds too (default: 1e-3)")
    parser.add_argument("--out", default=str(RESULTS))
    parser.add_argument("--markdown-only", action="store_true")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "hedged_certification.json"
    if args.markdown_only:
        (out / "hedged_certification.md").write_text(markdown(json.loads(path.read_text())["rows"]))
        return 0
    domains = args.domain or ["cartpole", "highway", "humanoid"]
    kept = json.loads(path.read_text())["rows"] if path.is_file() else []
    done = {(r["domain"], r["agent"]) for r in kept}
    rows = list(kept)
    for name in domains:
        for agent in load_agents(get_domain(name)):
            if (args.agent and agent.name not in args.agent) or (agent.domain, agent.name) in done:
                continue
            try:
                fit_avf(agent)
            except ValueError as e:
                print(f"[{name}/{agent.name}] no AVF ({e}): skipped", flush=True)
                continue
            rows += agent_rows(agent, args.trials, args.cap_factor, args.p0 or [1e-3])
            path.write_text(json.dumps({"seed": SEED, "rows": rows}, indent=2))  # resumable: one agent at a time
    text = markdown(rows)
    (out / "hedged_certification.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(refused_in_one_line(main))
