"""Coverage: how often each estimator's headline 95 % interval, and its certified bound, contain the true p.

Two testbeds where p is known exactly:

* every committed agent's outcome pool (P_X := uniform over the pool, p = its failure fraction),
  with the library's own estimators run on the pool as sampler and evaluator
  (``estimator.run(pool.sample, pool.evaluate, ...)``), the AVF fitted on the agent's training data
  only (:func:`harness.fit_avf`); the budgets are each estimator's episodes to a 3-approximation
  (``results/risk_estimation_<domain>.json``) and 4× that;
* ``advgym/Synthetic-v0`` (p and f* exact) with an exact, a blurred, a misplaced and a constant AVF,
  at the budgets this script finds the same way (200 trials, the grid of risk_estimation.py); and a
  two-mode variant whose AVF knows only one mode (9 % of p elsewhere), also at T = 1000 and 3000:
  the headline interval's assumption fails there, the certified bound must still hold.

Each cell runs ``--trials`` (500) independent estimates, trial t with seed 10_000 + t. With 500
trials a 95 % interval's coverage is measured to ± 1 point (binomial s.d. sqrt(0.95 · 0.05 / 500)).

    python benchmarks/coverage.py                       # everything (about an hour on 2 busy cores)
    python benchmarks/coverage.py --domain cartpole --trials 200
    python benchmarks/coverage.py --tail-model          # the table behind estimates.TAIL_FACTOR
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from advgym.wrappers.synthetic import SyntheticScenario
from harness.agent_pools import fit_avf, load_agents
from harness.agents import RESULTS, get_domain
from harness.curves import episodes_needed, grid, outside, vmc_exact
from harness.outcome_pool import refused_in_one_line

import advgym  # noqa: F401  (registers the env ids)
from advgym.estimation import AVFEstimator, Estimate, Seam, VMCEstimator, gamma_interval

SEED = 10_000
"""Trial t of every cell uses seed SEED + t (the budget searches use 0..199, so the two never share draws)."""


# -- one cell: many estimates of one p ----------------------------------------------------------
def run_vmc(sample: Any, evaluate: Any, episodes: int, seed: int) -> Estimate:
    """The library's VMC estimate from ``episodes`` draws of ``sample``, run by ``evaluate``."""
    return VMCEstimator().run(Seam(sample, evaluate), episodes=episodes, seed=seed).estimate


def run_avf(sample: Any, evaluate: Any, score: Any, episodes: int, seed: int) -> Estimate:
    """The library's AVF estimate (its defaults: α = ½, floor 0.1, its own pilot, sampler and normaliser)."""
    return AVFEstimator(None).run(Seam(sample, evaluate, score=score), episodes=episodes, seed=seed).estimate


def coverage_cell(run: Callable[[int], Estimate], p: float, trials: int) -> dict[str, Any]:
    """Run ``trials`` estimates (``run(seed)``) and measure both intervals against the true ``p``."""
    rows = [run(SEED + t) for t in range(trials)]
    low = np.array([e.ci_low for e in rows])
    high = np.array([e.ci_high for e in rows])
    cert = np.array([np.nan if e.certified_high is None else e.certified_high for e in rows])
    p_hat = np.array([e.p for e in rows])
    covered = (low <= p) & (p <= high)
    return {
        "trials": trials,
        "coverage": float(covered.mean()),
        "below": float((p < low).mean()),
        "above": float((p > high).mean()),
        "certified_coverage": float((p <= cert).mean()),
        "median_ci_high_over_p": float(np.median(high / p)),
        "median_certified_over_p": float(np.median(cert / p)),
        "mean_p_hat_over_p": float(p_hat.mean() / p),
    }


# -- outcome pools --------------------------------------------------------------------------------
def pool_rows(domain_name: str, trials: int) -> list[dict[str, Any]]:
    """Coverage for every agent of a domain that has a risk-estimation budget."""
    budgets = json.loads((RESULTS / f"risk_estimation_{domain_name}.json").read_text())
    by_agent = {a["agent"]: a for a in budgets["agents"]}
    out = []
    for agent in load_agents(get_domain(domain_name)):
        if agent.name not in by_agent:
            print(f"[{domain_name}/{agent.name}] skipped: no risk-estimation budget (p = {agent.p:.3g})", flush=True)
            continue
        fit_avf(agent)
        assert agent.scores is not None
        pool, row = agent.pool, by_agent[agent.name]
        estimators: dict[str, Callable[[int, int], Estimate]] = {
            "vmc": partial(run_vmc, pool.sample, pool.evaluate),
            "avf": partial(run_avf, pool.sample, pool.evaluate, pool.scorer(agent.scores)),
        }
        for name, run in estimators.items():
            base = row[f"{name}_episodes_to_95"]
            for mult in (1, 4):
                start = time.perf_counter()
                cell = coverage_cell(partial(run, base * mult), pool.p, trials)
                out.append({"domain": domain_name, "agent": agent.name, "p": pool.p, "estimator": name,
                            "budget": f"{mult}x", "episodes": base * mult, **cell})  # fmt: skip
                print(_line(out[-1], time.perf_counter() - start), flush=True)
    return out


# -- the synthetic domain ---------------------------------------------------------------------------
class SyntheticSeam:
    """Synthetic-v0 as sampler and evaluator: C ~ Bernoulli(f*(x)), coins from a generator seeded by the episode seeds.

    The same law as the env's episodes (not the same coins: one generator per call instead of one
    per episode, which is what makes 10⁷ episodes affordable).
    """

    def __init__(self, fstar: Callable[[np.ndarray], np.ndarray]) -> None:
        self.fstar, self.env = fstar, SyntheticScenario()

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self.env.sample_initial_conditions(n, rng)

    def evaluate(self, items: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        rng = np.random.default_rng([*np.asarray(seeds[:4], dtype=np.int64).tolist(), len(seeds)])
        return rng.random(len(items)) < self.fstar(np.asarray(items))


MAIN = SyntheticScenario()
_SIDE = SyntheticScenario(center=(0.25, 0.25), radius=0.0165 * np.sqrt(0.099), width=0.004 * np.sqrt(0.099))
SYNTHETIC_AVFS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "exact": MAIN.failure_probability,
    "blurred (wider, 1.2 radii off)": SyntheticScenario(
        center=(0.52, 0.5), radius=0.04, width=0.01
    ).failure_probability,
    "misplaced (3 radii off)": SyntheticScenario(center=(0.55, 0.5)).failure_probability,
    "constant 0.01": lambda x: np.full(len(x), 0.01),
}


def two_modes(x: np.ndarray) -> np.ndarray:
    """f* with a second, smaller mode at (0.25, 0.25) worth ≈ 9 % of p, which the 'exact' AVF does not know."""
    return np.minimum(MAIN.failure_probability(x) + _SIDE.failure_probability(x), 1.0)


def avf_budget(seam: SyntheticSeam, avf: Callable[[np.ndarray], np.ndarray], p: float, t_cap: int = 200_000) -> int:
    """The AVF estimator's episodes to a 3-approximation at 95 % (200 trials; horizon grows 4× until it settles)."""
    estimator = AVFEstimator(None, normalizer_samples=100_000)
    t_max = 256
    while True:
        ts = grid(t_max)
        miss = np.zeros(len(ts))
        for trial in range(200):
            record = estimator.run(Seam(seam.sample, seam.evaluate, score=avf), episodes=t_max, seed=trial)
            miss += outside(record.running_p()[ts - 1], p)
        need = episodes_needed(ts, miss / 200)
        if (need is not None and miss[-1] / 200 < 0.025) or t_max >= t_cap:
            return int(need if need is not None else t_max)
        t_max *= 4


def synthetic_rows(trials: int) -> list[dict[str, Any]]:
    """Coverage on Synthetic-v0 for each AVF, and on the two-mode variant (assumption violated)."""
    out = []
    one_mode = MAIN.true_failure_probability()
    cases = [(name, MAIN.failure_probability, avf, one_mode) for name, avf in SYNTHETIC_AVFS.items()]
    cases.append(("exact for one of two modes (9 % of p missed)", two_modes, MAIN.failure_probability,
                  one_mode + _SIDE.true_failure_probability()))  # fmt: skip
    for name, fstar, avf, p in cases:
        seam = SyntheticSeam(fstar)
        ts = grid(int(30 / p))
        budgets = {"vmc": episodes_needed(ts, vmc_exact(p, ts)) or int(ts[-1]), "avf": avf_budget(seam, avf, p)}
        estimators: dict[str, Callable[[int, int], Estimate]] = {
            "vmc": partial(run_vmc, seam.sample, seam.evaluate),
            "avf": partial(run_avf, seam.sample, seam.evaluate, avf),
        }
        for est_name, run in estimators.items():
            if est_name == "vmc" and name != "exact" and p == one_mode:
                continue  # VMC does not use the AVF: one row set for the domain is enough
            sizes = [(f"{mult}x", budgets[est_name] * mult) for mult in (1, 4)]
            if est_name == "avf" and p != one_mode:
                sizes += [("fixed", 1000), ("fixed", 3000)]  # where the missed mode starts to matter
            for budget, n in sizes:
                start = time.perf_counter()
                cell = coverage_cell(partial(run, n), p, trials)
                out.append({"domain": "synthetic", "agent": name, "p": p, "estimator": est_name,
                            "budget": budget, "episodes": n, **cell})  # fmt: skip
                print(_line(out[-1], time.perf_counter() - start), flush=True)
    return out


# -- the tail model behind TAIL_FACTOR -------------------------------------------------------------
def tail_model(trials: int = 1000, factors: tuple[float, ...] = (1, 2, 3, 5, 8), seed: int = 0) -> list[dict[str, Any]]:
    """Coverage of the headline interval when the step is c × the heaviest failure seen, on a Pareto tail of weights.

    T = 10,000 episodes, failures with probability λ / T each, weights with density ∝ w^-(1+a) on
    [1, R]: a = 1 spreads p's share evenly over log-weight (an AVF that ranks failures but
    under-rates some by up to R×), a = 0.75 puts more of it on the heaviest.
    """
    rng = np.random.default_rng(seed)
    rows = []
    for a in (1.0, 0.75):
        for ratio in (10, 100, 1000):
            for lam in (3, 10, 30, 100):
                t, pi = 10_000, lam / 10_000
                if a == 1:
                    mean_w = np.log(ratio) / (1 - 1 / ratio)
                else:
                    mean_w = (a / (a - 1)) * (1 - ratio ** (1 - a)) / (1 - ratio**-a)
                p = pi * mean_w
                covered = np.zeros(len(factors))
                for _ in range(trials):
                    k = rng.binomial(t, pi)
                    w = (1 - rng.random(k) * (1 - ratio**-a)) ** (-1 / a)
                    p_hat = w.sum() / t
                    var = (np.sum(w * w) - t * p_hat**2) / (t * (t - 1))
                    heaviest = w.max() if k else ratio
                    for i, c in enumerate(factors):
                        low, high = gamma_interval(p_hat, var, min(c * heaviest, ratio) / t, 0.95)
                        covered[i] += low <= p <= high
                rows.append({"a": a, "weight_range": ratio, "expected_failures": lam,
                             **{f"c={c:g}": covered[i] / trials for i, c in enumerate(factors)}})  # fmt: skip
    return rows


# -- output ---------------------------------------------------------------------------------------
def _line(r: dict[str, Any], seconds: float) -> str:
    return (f"[{r['domain']}/{r['agent']}] {r['estimator']} T={r['episodes']}: covers {r['coverage']:.3f} "
            f"(ci_high {r['median_ci_high_over_p']:.1f}x p), certified {r['certified_coverage']:.3f} "
            f"({r['median_certified_over_p']:.1f}x p), {seconds:.0f}s")  # fmt: skip


def markdown(rows: list[dict[str, Any]]) -> str:
    trials = {r["trials"] for r in rows}
    sd = max(np.sqrt(0.95 * 0.05 / t) for t in trials)
    lines = [
        f"## Coverage of the 95 % intervals ({'/'.join(map(str, sorted(trials)))} trials per row)", "",
        "p exact (the pool's failure fraction; the synthetic domain's integral). `headline`: the share of trials "
        "with ci_low ≤ p ≤ ci_high (below / above: p under ci_low / over ci_high); `certified`: the share with "
        f"p ≤ certified_high. A measured coverage has binomial s.d. ≤ {100 * sd:.1f} points. The widths are "
        "medians over the trials, as multiples of p. T: each estimator's episodes to a 3-approximation (1x) "
        "and 4x that (fixed: a chosen T).", "",
        "| domain | agent | p | estimator | T | headline | below / above | ci_high / p | certified | "
        "certified / p |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in rows:
        lines.append(
            f"| {r['domain']} | {r['agent']} | {r['p']:.2e} | {r['estimator']} | {r['episodes']} ({r['budget']}) | "
            f"{100 * r['coverage']:.1f} % | {100 * r['below']:.1f} / {100 * r['above']:.1f} | "
            f"{r['median_ci_high_over_p']:.1f} | {100 * r['certified_coverage']:.1f} % | "
            f"{r['median_certified_over_p']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def tail_markdown(rows: list[dict[str, Any]]) -> str:
    factors = [k for k in rows[0] if k.startswith("c=")]
    lines = ["## The tail model behind TAIL_FACTOR (coverage of the headline interval, 1000 trials)", "",
             "| a | weight range | expected failures | " + " | ".join(factors) + " |",
             "|---|---|---|" + "---|" * len(factors)]  # fmt: skip
    for r in rows:
        cells = " | ".join(f"{100 * r[f]:.1f} %" for f in factors)
        lines.append(f"| {r['a']} | {r['weight_range']} | {r['expected_failures']} | {cells} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", action="append", help="cartpole, highway, humanoid or synthetic (default: all)")
    parser.add_argument("--trials", type=int, default=500)
    parser.add_argument("--tail-model", action="store_true", help="only the table behind TAIL_FACTOR")
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.tail_model:
        rows = tail_model()
        (out / "coverage_tail_model.json").write_text(json.dumps(rows, indent=2))
        text = tail_markdown(rows)
        (out / "coverage_tail_model.md").write_text(text)
        print(text)
        return 0
    order = ["cartpole", "highway", "humanoid", "synthetic"]
    domains = args.domain or order
    # Rows of the domains not run now are kept from an earlier run, so one domain can be redone alone; the file
    # keeps the domains in one order whichever were run.
    previous = out / "coverage.json"
    kept = json.loads(previous.read_text())["rows"] if previous.is_file() else []
    rows = [r for r in kept if r["domain"] not in domains]
    for name in domains:
        rows += synthetic_rows(args.trials) if name == "synthetic" else pool_rows(name, args.trials)
        rows.sort(key=lambda r: order.index(r["domain"]) if r["domain"] in order else len(order))  # stable
        (out / "coverage.json").write_text(json.dumps({"trials": args.trials, "seed": SEED, "rows": rows}, indent=2))
    text = markdown(rows)
    (out / "coverage.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(refused_in_one_line(main))
