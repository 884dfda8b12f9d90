"""How wide the AVF estimator's headline interval is against the normal one, and what a narrower one would cover.

On the final agents' pools (P_X := uniform over the pool, p exact), at the budgets of the coverage
table (``results/coverage.json``: each estimator's episodes to a 3-approximation, and 4× that),
``--trials`` (200) AVF estimates with the trial seeds of ``benchmarks/coverage.py`` (10_000 + t, so
the headline column repeats that table's first trials). For each, three 95 % intervals of the same p̂:

* ``headline``: the library's (Fay–Feuer gamma with "one more failure" of weight w*, w* up to
  :data:`advgym.estimation.intervals.TAIL_FACTOR` × the heaviest failure seen, and the floor allowance);
* ``fay-feuer``: the same gamma interval with Fay & Feuer's own step, the heaviest failure seen;
* ``normal``: p̂ ± 1.96 se.

Reported: each one's coverage (binomial s.d. ≤ 1.6 points at 200 trials), and over the trials with
≥ 10 effective failures (ess_f = (Σ w_f)² / Σ w_f²) the headline's median width over the normal
width and each interval's coverage there. A narrower headline is worth shipping only where it keeps
≥ 95 % coverage on every agent.

With ``--adaptive``, instead: the adaptive estimator (:class:`advgym.AdaptiveAVFEstimator`, its
defaults: stratified by P_X's components, two stages, α from the first) beside the plain one at the
same T and seeds, T from a grid that includes the coverage table's 1x and 4x budgets of the plain
estimator: coverage of both upper ends, median ci_high/p, median p̂/p and P(p̂ ∉ (p/3, 3p)), in
``interval_width_adaptive.{json,md}``; with them, as an ablation, the adaptive estimator whose
floor in each component is relative to that component's own mean of f^α (:class:`ComponentFloorEstimator`).

    python benchmarks/interval_width.py                    # the three final agents (≈ 20 min under load)
    python benchmarks/interval_width.py --domain cartpole --trials 100
    python benchmarks/interval_width.py --adaptive --trials 300
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness.agent_pools import AgentPool, fit_avf, load_agents
from harness.agents import RESULTS, get_domain
from harness.outcome_pool import refused_in_one_line
from harness.pool_components import components

from advgym.data.dataset import atomic_write_json
from advgym.estimation import AdaptiveAVFEstimator, AVFEstimator, Seam, gamma_interval

SEED = 10_000
"""The trial seeds of benchmarks/coverage.py."""
EFFECTIVE_FAILURES = 10


def trial(agent: AgentPool, episodes: int, seed: int) -> dict[str, float]:
    """One AVF estimate on the pool: its three intervals and its effective failures."""
    assert agent.scores is not None
    record = AVFEstimator(None).run(
        Seam(agent.pool.sample, agent.pool.evaluate, score=agent.pool.scorer(agent.scores)),
        episodes=episodes,
        seed=seed,
    )
    est, plan = record.estimate, record.plan
    assert plan is not None and record.acceptance is not None
    weights = plan.normalizer / record.acceptance
    failing = weights[record.failure]
    step = float(failing.max()) / episodes if failing.size else float(est.details.max_weight or 0.0) / episodes
    ff_low, ff_high = gamma_interval(est.p, est.std_error**2, step, est.confidence)
    return {"p_hat": est.p, "low": est.ci_low, "high": est.ci_high, "ff_low": ff_low, "ff_high": ff_high,
            "n_low": est.p - 1.96 * est.std_error, "n_high": est.p + 1.96 * est.std_error,
            "ess_f": est.details.failure_effective_sample_size}  # fmt: skip


def cell(agent: AgentPool, budget: str, episodes: int, trials: int) -> dict[str, Any]:
    r = {k: np.array(v) for k, v in _columns([trial(agent, episodes, SEED + t) for t in range(trials)]).items()}
    p = agent.p
    covered = {name: (r[f"{pre}low"] <= p) & (p <= r[f"{pre}high"])
               for name, pre in (("headline", ""), ("fay_feuer", "ff_"), ("normal", "n_"))}  # fmt: skip
    many = r["ess_f"] >= EFFECTIVE_FAILURES
    width, normal = r["high"] - r["low"], r["n_high"] - r["n_low"]
    row = {"domain": agent.domain, "agent": agent.name, "p": p, "budget": budget, "episodes": episodes,
           "trials": trials, "many_failures": float(many.mean()),
           "median_ci_high_over_p": float(np.median(r["high"] / p)),
           "median_ff_high_over_p": float(np.median(r["ff_high"] / p)),
           "median_p_hat_over_p": float(np.median(r["p_hat"] / p))}  # fmt: skip
    for name, hit in covered.items():
        row[f"{name}_coverage"] = float(hit.mean())
        row[f"{name}_coverage_many"] = float(hit[many].mean()) if many.any() else None
    row["median_width_over_normal_many"] = float(np.median(width[many] / normal[many])) if many.any() else None
    return row


ADAPTIVE_GRID = {"cartpole": (500, 2000), "highway": (100, 1000), "humanoid": (100, 400)}
"""Budgets beside the coverage table's two (the adaptive estimator's interval at small and large T)."""


class ComponentFloorEstimator(AdaptiveAVFEstimator):
    """The adaptive estimator with each component's floor relative to that component's own mean of f^α.

    An ablation: the library's estimator has one floor for all components, relative to all of P_X.
    """

    def _proposal(self, f: np.ndarray, alpha: float, f_all: np.ndarray) -> Any:
        return super()._proposal(f, alpha, f)


ESTIMATORS = ("avf", "avf-adaptive", "avf-adaptive, per-component floor")


def adaptive_cell(agent: AgentPool, episodes: int, trials: int, names: list[str]) -> list[dict[str, Any]]:
    """The estimators ``names`` at T = ``episodes``, the same seeds: coverage, widths, accuracy."""
    assert agent.scores is not None
    pool, p = agent.pool, agent.p
    score, sample_components = pool.scorer(agent.scores), pool.component_sampler(components(pool))

    def run(name: str, seed: int) -> Any:
        if name == "avf":
            return AVFEstimator(None).run(Seam(pool.sample, pool.evaluate, score=score), episodes=episodes, seed=seed)
        estimator = AdaptiveAVFEstimator(None) if name == "avf-adaptive" else ComponentFloorEstimator(None)
        return estimator.run(
            Seam(pool.sample, pool.evaluate, score=score, sample_components=sample_components),
            episodes=episodes,
            seed=seed,
        )

    rows = []
    for name in names:
        ests = [run(name, SEED + t).estimate for t in range(trials)]
        p_hat = np.array([e.p for e in ests])
        high = np.array([e.ci_high for e in ests])
        certified = np.array([e.certified_high or 1.0 for e in ests])
        rows.append({"domain": agent.domain, "agent": agent.name, "p": p, "episodes": episodes, "trials": trials,
                     "estimator": name,
                     "coverage": float(np.mean([e.ci_low <= p <= e.ci_high for e in ests])),
                     "certified_coverage": float(np.mean(p <= certified)),
                     "median_ci_high_over_p": float(np.median(high / p)),
                     "median_certified_over_p": float(np.median(certified / p)),
                     "median_p_hat_over_p": float(np.median(p_hat / p)),
                     "outside_3": float(np.mean((p_hat < p / 3) | (p_hat > 3 * p)))})  # fmt: skip
    return rows


def adaptive_markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        f"## The adaptive estimator's interval beside the plain one's ({rows[0]['trials']} trials per row)", "",
        "Both estimators at the same T with the same trial seeds, on the final agents' pools (P_X := uniform over "
        "the pool, p exact). Coverage: the share of trials whose 95 % interval holds p (binomial s.d. ≤ "
        f"{100 * np.sqrt(0.05 * 0.95 / rows[0]['trials']):.1f} points at 95 %); widths are medians over the trials "
        "as multiples of p; the last column is the share of estimates outside (p/3, 3p).", "",
        "| domain | agent | p | T | estimator | headline coverage | median ci_high / p | certified coverage "
        "| median certified / p | median p̂/p | P(p̂ ∉ (p/3, 3p)) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in sorted(rows, key=lambda r: (r["domain"], r["episodes"], ESTIMATORS.index(r["estimator"]))):
        lines.append(
            f"| {r['domain']} | {r['agent']} | {r['p']:.2e} | {r['episodes']} | {r['estimator']} | "
            f"{100 * r['coverage']:.1f} % | {r['median_ci_high_over_p']:.1f} | {100 * r['certified_coverage']:.1f} % | "
            f"{r['median_certified_over_p']:.0f} | {r['median_p_hat_over_p']:.2f} | {100 * r['outside_3']:.1f} % |"
        )
    return "\n".join(lines) + "\n"


def _columns(rows: list[dict[str, float]]) -> dict[str, list[float]]:
    return {k: [row[k] for row in rows] for k in rows[0]}


def markdown(rows: list[dict[str, Any]]) -> str:
    def pct(v: float | None) -> str:
        return "—" if v is None else f"{100 * v:.1f} %"

    lines = [
        f"## The AVF estimator's headline interval against narrower ones ({rows[0]['trials']} trials per row)", "",
        "Coverage of p by three 95 % intervals of the same estimate (binomial s.d. ≤ 1.6 points): the headline, "
        "Fay–Feuer's gamma interval with its own step (the heaviest failure seen), and the normal p̂ ± 1.96 se; "
        "then, over the trials with ≥ 10 effective failures, the share of such trials, the headline's median width "
        "over the normal width, and each interval's coverage there.", "",
        "| domain | agent | p | T | median p̂/p | headline | Fay–Feuer | normal | ci_high/p (headline / F–F) "
        "| ≥ 10 eff. failures | width / normal | headline | Fay–Feuer | normal |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in rows:
        ratio = r["median_width_over_normal_many"]
        lines.append(
            f"| {r['domain']} | {r['agent']} | {r['p']:.2e} | {r['episodes']} ({r['budget']}) | "
            f"{r['median_p_hat_over_p']:.2f} | {pct(r['headline_coverage'])} | {pct(r['fay_feuer_coverage'])} | "
            f"{pct(r['normal_coverage'])} | {r['median_ci_high_over_p']:.2f} / {r['median_ff_high_over_p']:.2f} | "
            f"{pct(r['many_failures'])} | {'—' if ratio is None else f'{ratio:.2f}'} | "
            f"{pct(r['headline_coverage_many'])} | {pct(r['fay_feuer_coverage_many'])} | "
            f"{pct(r['normal_coverage_many'])} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", action="append", help="cartpole, highway or humanoid (default: all)")
    parser.add_argument("--agent", action="append", help="agents (default: s0-final)")
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--adaptive", action="store_true", help="the adaptive estimator beside the plain one")
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    budgets = json.loads((Path(RESULTS) / "coverage.json").read_text())["rows"]
    if args.adaptive:
        return adaptive_main(args, out, budgets)
    path = out / "interval_width.json"
    rows: list[dict[str, Any]] = json.loads(path.read_text())["rows"] if path.is_file() else []
    done = {(r["domain"], r["agent"], r["budget"]) for r in rows}
    for agent in chosen_agents(args):
        for b in budgets:
            key = (agent.domain, agent.name, b["budget"])
            if (b["domain"], b["agent"], b["estimator"]) != (agent.domain, agent.name, "avf") or key in done:
                continue
            with _timed(agent, int(b["episodes"])):
                rows.append(cell(agent, b["budget"], int(b["episodes"]), args.trials))
                atomic_write_json(path, {"seed": SEED, "rows": rows})  # resumable, cell by cell
    text = markdown(rows)
    (out / "interval_width.md").write_text(text)
    print(text)
    return 0


@contextmanager
def _timed(agent: AgentPool, episodes: int) -> Iterator[None]:
    """Print how long the block took for ``agent`` at T = ``episodes``."""
    start = time.perf_counter()
    yield
    print(f"[{agent.domain}/{agent.name}] T = {episodes}: {time.perf_counter() - start:.0f} s", flush=True)


def chosen_agents(args: argparse.Namespace) -> Iterator[AgentPool]:
    """The agents ``--domain`` and ``--agent`` name (default: each domain's final agent), their AVFs fitted."""
    for name in args.domain or ["cartpole", "highway", "humanoid"]:
        for agent in load_agents(get_domain(name)):
            if agent.name in (args.agent or ["s0-final"]):
                fit_avf(agent)
                yield agent


def adaptive_main(args: argparse.Namespace, out: Path, budgets: list[dict[str, Any]]) -> int:
    path = out / "interval_width_adaptive.json"
    rows: list[dict[str, Any]] = json.loads(path.read_text())["rows"] if path.is_file() else []
    done = {(r["domain"], r["agent"], r["episodes"], r["estimator"]) for r in rows}
    for agent in chosen_agents(args):
        plain = [int(b["episodes"]) for b in budgets
                 if (b["domain"], b["agent"], b["estimator"]) == (agent.domain, agent.name, "avf")]  # fmt: skip
        for episodes in sorted({*plain, *ADAPTIVE_GRID.get(agent.domain, ())}):
            names = [n for n in ESTIMATORS if (agent.domain, agent.name, episodes, n) not in done]
            if not names:
                continue
            with _timed(agent, episodes):
                rows += adaptive_cell(agent, episodes, args.trials, names)
                atomic_write_json(path, {"seed": SEED, "rows": rows})  # resumable, T by T
    text = adaptive_markdown(rows)
    (out / "interval_width_adaptive.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(refused_in_one_line(main))
