"""Anytime-valid runs on every committed agent's pool: coverage at the stopping time, and the episodes to stop.

For each agent (P_X := uniform over its pool, p exact) and each estimator, ``--trials`` (500)
independent runs of the library's anytime method (:mod:`advgym.estimation.anytime`) with the pool as sampler
and evaluator: VMC on the items of :func:`advgym.estimation.anytime.vmc_items`, the AVF estimator (its
defaults: α = ½, floor 0.1) on the plan of :meth:`advgym.estimation.AVFEstimator.anytime_plan` (its own pilot,
rejection sampler and Ẑ from the pool's draws), the AVF fitted on the agent's training data only.
Each run goes to a cap of ``--cap-factor`` / p episodes, and its confidence sequence is read at the
library's look times (:func:`advgym.estimation.anytime.sequence.check_schedule`) by
:func:`advgym.estimation.anytime.sequence.bounds_path`, which is what :func:`advgym.estimation.anytime.run_sequence`
computes as it goes (``tests/test_anytime.py`` checks that it stops at the first look that meets its target).
From one run, four stopping rules:

* precision ρ = 3 and ρ = 2: the first look with high / low ≤ ρ²; covered if low ≤ p ≤ high there;
* certify p₀ = 3p and p₀ = 10p: the first look with high < p₀ ("p < p₀", right) or low > p₀ (wrong).

Trial t uses seed 20_000 + t. With 500 trials a coverage of 95 % is measured to ± 1 point (binomial
s.d.); a median's 95 % interval is the order-statistic one.

    python benchmarks/anytime.py                      # every domain (≈ 30 min on a busy core)
    python benchmarks/anytime.py --domain highway --trials 100
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness.agent_pools import AgentPool, fit_avf, load_agents
from harness.agents import RESULTS, get_domain
from harness.outcome_pool import refused_in_one_line
from harness.sequences import CHUNK, SEED, trial_sequences

from advgym.estimation.anytime import bounds_path, check_schedule

RULES = {"rho=3": ("precision", 3.0), "rho=2": ("precision", 2.0), "p0=3p": ("certify", 3.0),
         "p0=10p": ("certify", 10.0)}  # fmt: skip


def stops(low: np.ndarray, high: np.ndarray, times: np.ndarray, p: float) -> dict[str, dict[str, np.ndarray]]:
    """For each rule, per trial: the episodes at its stop (cap+1 if none), covered, decided wrongly."""
    out = {}
    for name, (kind, value) in RULES.items():
        if kind == "precision":
            hit = (low > 0) & (high <= value**2 * low)
            wrong = np.zeros_like(hit)
        else:
            p0 = value * p
            hit = (high < p0) | (low > p0)
            wrong = low > p0
        any_hit = hit.any(axis=1)
        j = np.where(any_hit, np.argmax(hit, axis=1), len(times) - 1)
        rows = np.arange(len(low))
        lo, hi = low[rows, j], high[rows, j]
        out[name] = {
            "episodes": np.where(any_hit, times[j], times[-1] + 1),
            "covered": (lo <= p) & (p <= hi),
            "wrong": wrong[rows, j] & any_hit,
            "within": np.sqrt(lo * hi) / p,
        }
    return out


def median_ci(x: np.ndarray) -> tuple[float, float, float]:
    """The median and its 95 % order-statistic interval."""
    s, n = np.sort(x), len(x)
    lo, hi = int(stats.binom.ppf(0.025, n, 0.5)), int(stats.binom.ppf(0.975, n, 0.5))
    return float(np.median(s)), float(s[max(lo - 1, 0)]), float(s[min(hi, n - 1)])


def agent_rows(agent: AgentPool, trials: int, cap_factor: float, methods: tuple[str, ...]) -> list[dict[str, Any]]:
    p = agent.p
    cap = int(np.ceil(cap_factor / p))
    times = check_schedule(cap)
    rows = []
    for method in methods:
        start = time.perf_counter()
        parts: dict[str, dict[str, list[np.ndarray]]] = {r: {} for r in RULES}
        w_max = []
        for first in range(0, trials, CHUNK):
            seqs = [trial_sequences(agent, method, cap, SEED + t) for t in range(first, min(first + CHUNK, trials))]
            y = np.stack([s[0] for s in seqs])
            split = seqs[0][3]
            path = bounds_path(y, times, split=split)
            scale_low = np.array([s[1] for s in seqs])[:, None]
            scale_high = np.array([s[2] for s in seqs])[:, None]
            w_max += [s[2] for s in seqs]
            low, high = scale_low * path[:, :, 0], np.minimum(1.0, scale_high * path[:, :, 1])
            for rule, values in stops(low, high, times, p).items():
                for key, v in values.items():
                    parts[rule].setdefault(key, []).append(v)
        for rule in RULES:
            r = {k: np.concatenate(v) for k, v in parts[rule].items()}
            stopped = r["episodes"] <= cap
            med, med_lo, med_hi = median_ci(r["episodes"].astype(np.float64))
            rows.append({
                "domain": agent.domain, "agent": agent.name, "p": p, "method": method, "rule": rule,
                "trials": trials, "cap": cap, "coverage": float(r["covered"].mean()),
                "wrong": float(r["wrong"].mean()), "stopped": float(stopped.mean()),
                "median_episodes": med, "median_episodes_ci": [med_lo, med_hi],
                "median_episodes_times_p": med * p,
                "max_weight_median": float(np.median(w_max)) if method == "avf" else None,
            })  # fmt: skip
        print(f"[{agent.domain}/{agent.name}] {method}: p = {p:.3g}, cap {cap}, "
              + "; ".join(f"{x['rule']} {x['median_episodes']:.0f} ({100 * x['coverage']:.1f} %)"
                          for x in rows if x["method"] == method)
              + f", {time.perf_counter() - start:.0f} s", flush=True)  # fmt: skip
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    trials = sorted({r["trials"] for r in rows})
    sd = max(np.sqrt(0.95 * 0.05 / t) for t in trials)
    lines = [
        f"## Anytime-valid runs: episodes to stop, and coverage at the stop ({'/'.join(map(str, trials))} trials)", "",
        "Each cell: the median episodes to stop [its 95 % interval] and, in parentheses, the share of trials whose "
        "95 % confidence sequence contains p at the stop (binomial s.d. ≤ "
        f"{100 * sd:.1f} points). ρ = 3 / 2: stop at high/low ≤ ρ²; p₀ = 3p / 10p: stop when high < p₀ (or low > p₀, "
        "a wrong decision: none happened where the wrong column says 0). `>cap` marks a median beyond the cap "
        "(cap = 60/p). Bounds valid for any AVF (nothing assumed about where failures are).", "",
        "| domain | agent | p | method | ρ = 3 | ρ = 2 | certify p₀ = 3p | certify p₀ = 10p | wrong | w_max |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    keys = sorted({(r["domain"], r["agent"], r["method"]) for r in rows}, key=lambda k: (k[0], k[1], k[2] != "vmc"))
    for domain, agent, method in keys:
        cells, wrong, p, w = [], 0.0, 0.0, None
        for rule in RULES:
            r = next(x for x in rows if (x["domain"], x["agent"], x["method"], x["rule"]) == (domain, agent, method,
                                                                                              rule))  # fmt: skip
            p, w, wrong = r["p"], r["max_weight_median"], max(wrong, r["wrong"])
            lo, hi = r["median_episodes_ci"]
            if RULES[rule][0] == "certify" and RULES[rule][1] * r["p"] >= 1:
                cells.append("— (p₀ ≥ 1)")
                continue
            med = ">cap" if r["median_episodes"] > r["cap"] else f"{r['median_episodes']:.0f} [{lo:.0f}, {hi:.0f}]"
            cells.append(f"{med} ({100 * r['coverage']:.1f} %)")
        lines.append(f"| {domain} | {agent} | {p:.2e} | {method} | " + " | ".join(cells)
                     + f" | {100 * wrong:.1f} % | {'' if w is None else f'{w:.1f}'} |")  # fmt: skip
    lines += ["", "Ratio VMC / AVF of the median episodes to stop (above 1: the AVF stops sooner; < : the AVF's "
              "median is beyond the cap, so the ratio is at most this):", "",
              "| domain | agent | ρ = 3 | ρ = 2 | p₀ = 3p | p₀ = 10p |", "|---|---|---|---|---|---|"]  # fmt: skip
    for domain, agent in sorted({(r["domain"], r["agent"]) for r in rows}):
        ratios = []
        for rule in RULES:
            pick = {x["method"]: x for x in rows if (x["domain"], x["agent"], x["rule"]) == (domain, agent, rule)}
            if not {"vmc", "avf"} <= set(pick):
                ratios.append("no AVF")
                continue
            vmc, avf = (pick[m]["median_episodes"] for m in ("vmc", "avf"))
            beyond = "<" if avf > pick["avf"]["cap"] else ""  # the AVF's median is past the cap: a bound
            ratios.append(f"{beyond}{vmc / avf:.2f}")
        lines.append(f"| {domain} | {agent} | " + " | ".join(ratios) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", action="append", help="cartpole, highway or humanoid (default: all)")
    parser.add_argument("--agent", action="append", help="only these agents (names as in harness/agents.py)")
    parser.add_argument("--trials", type=int, default=500)
    parser.add_argument("--cap-factor", type=float, default=60.0, help="each run's cap, in units of 1/p")
    parser.add_argument("--out", default=str(RESULTS))
    parser.add_argument("--markdown-only", action="store_true", help="rewrite anytime.md from anytime.json")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.markdown_only:
        (out / "anytime.md").write_text(markdown(json.loads((out / "anytime.json").read_text())["rows"]))
        return 0
    domains = args.domain or ["cartpole", "highway", "humanoid"]
    previous = out / "anytime.json"
    kept = json.loads(previous.read_text())["rows"] if previous.is_file() else []
    rows = [r for r in kept if r["domain"] not in domains or (args.agent and r["agent"] not in args.agent)]
    for name in domains:
        for agent in load_agents(get_domain(name)):
            if args.agent and agent.name not in args.agent:
                continue
            try:
                fit_avf(agent)
                methods: tuple[str, ...] = ("vmc", "avf")
            except ValueError as e:  # e.g. an early checkpoint whose training episodes all failed
                print(f"[{name}/{agent.name}] no AVF ({e}): VMC only", flush=True)
                methods = ("vmc",)
            rows += agent_rows(agent, args.trials, args.cap_factor, methods)
            (out / "anytime.json").write_text(json.dumps({"seed": SEED, "rows": rows}, indent=2))
    text = markdown(rows)
    (out / "anytime.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(refused_in_one_line(main))
