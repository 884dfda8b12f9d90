"""Risk estimation on outcome pools: the paper's Figure 1, by lookup.

For each agent with a pool (P_X := uniform over it, so the true p is the pool's failure fraction):
the probability that an estimate p̂ from T episodes falls outside (p/3, 3p), against T, for the
library's own estimators run on the pool as sampler and evaluator (``estimator.run(pool.sample,
pool.evaluate, ...)``, :mod:`advgym.sampling`):

* VMC (:class:`advgym.VMCEstimator`): T entries drawn with replacement, p̂ = failures / T; the exact
  binomial curve is drawn beside it as a check;
* the AVF estimator (:class:`advgym.AVFEstimator`, Algorithm 1) with the agent's AVF at its θ
  (scores precomputed per entry): its pilot, its rejection sampler and its estimate of Z, from the
  pool's draws, exactly as a user's run makes them.

Each trial runs one estimate of ``T_max`` episodes and reads p̂ at every T of the grid off its
prefix (``record.running_p()``: the estimate from the first T episodes, with the normaliser of
the full plan), so the curve costs one run per trial. Trial ``t`` uses seed ``seed + t``, so the
estimate at T_max is exactly ``estimator.run(..., episodes=T_max, seed=seed + t).estimate``.

    python benchmarks/risk_estimation.py --domain cartpole
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parent))
from agents import REPO, get_domain
from harness import AgentPool, fit_avf, load_agents
from outcome_pool import OutcomePool

from advgym.estimators import AVFEstimator, VMCEstimator

RESULTS = REPO / "benchmarks" / "results"
RHO, DELTA = 3.0, 0.05
ALPHA, FLOOR = 0.5, 0.1  # the AVF estimator's defaults (advgym.AVFEstimator), the paper's α
NORMALIZER_SAMPLES = 100_000
"""m, the P_X draws behind Ẑ: the floor of the estimator's default (which grows as 100 T), fixed so that
the long horizons of the rare agents stay affordable; Ẑ's error is then ≈ 0.3-2 %, within the interval."""


def grid(t_max: int, points: int = 40, t_min: int = 10) -> np.ndarray:
    """Log-spaced episode counts from ``t_min`` to ``t_max``."""
    return np.unique(np.geomspace(t_min, max(t_max, t_min + 1), points).round().astype(np.int64))


def outside(estimates: np.ndarray, p: float, rho: float = RHO) -> np.ndarray:
    """Whether each estimate misses the open interval (p/ρ, ρp)."""
    return (estimates <= p / rho) | (estimates >= rho * p)


def vmc_curve(pool: OutcomePool, ts: np.ndarray, trials: int, seed: int = 0) -> np.ndarray:
    """P(p̂_VMC ∉ (p/3, 3p)) at every T in ``ts``, over ``trials`` runs of the VMC estimator on the pool."""
    estimator = VMCEstimator()
    misses = np.zeros(len(ts))
    for t in range(trials):
        record = estimator.run(pool.sample, pool.evaluate, episodes=int(ts[-1]), seed=seed + t)
        misses += outside(record.running_p()[ts - 1], pool.p)
    return misses / trials


def vmc_exact(p: float, ts: np.ndarray, rho: float = RHO) -> np.ndarray:
    """The same probability for VMC exactly: failures ~ Binomial(T, p)."""
    lo = np.floor(ts * p / rho + 1e-12)  # p̂ <= p/ρ  <=>  k <= T p / ρ
    hi = np.ceil(ts * p * rho - 1e-12)  # p̂ >= ρ p  <=>  k >= T p ρ
    return stats.binom.cdf(lo, ts, p) + stats.binom.sf(hi - 1, ts, p)


def proposal_weights(scores: np.ndarray, alpha: float = ALPHA, floor: float = FLOOR) -> np.ndarray:
    """h at every pool entry for the proposal a pilot of the whole pool would fix (q ∝ h · P_X)."""
    f = np.asarray(scores, dtype=np.float64)
    return AVFEstimator(None, alpha=alpha, floor=floor).proposal(f)(f)


def avf_curve(
    pool: OutcomePool, scores: np.ndarray, ts: np.ndarray, trials: int, seed: int = 0, alpha: float = ALPHA,
    floor: float = FLOOR,
) -> np.ndarray:  # fmt: skip
    """P(p̂_AVF ∉ (p/3, 3p)) at every T in ``ts``, over ``trials`` runs of the AVF estimator on the pool."""
    estimator = AVFEstimator(None, alpha=alpha, floor=floor, normalizer_samples=NORMALIZER_SAMPLES)
    score = pool.scorer(scores)
    misses = np.zeros(len(ts))
    for t in range(trials):
        record = estimator.run(pool.sample, pool.evaluate, episodes=int(ts[-1]), seed=seed + t, score=score)
        misses += outside(record.running_p()[ts - 1], pool.p)
    return misses / trials


def episodes_needed(ts: np.ndarray, miss: np.ndarray, delta: float = DELTA) -> int | None:
    """Smallest T of the grid from which on every point has P(outside) < δ (None if the grid never gets there)."""
    above = np.flatnonzero(miss >= delta)
    if len(above) == 0:
        return int(ts[0])
    if above[-1] == len(ts) - 1:
        return None
    return int(ts[above[-1] + 1])


SENSITIVITY_ALPHAS = (0.25, 1.0)
"""The AVF estimator is also replayed with these α (the headline uses the paper's ½)."""


def avf_episodes(
    pool: OutcomePool, scores: np.ndarray, t_cap: int, trials: int, seed: int, points: int, alpha: float = ALPHA
) -> tuple[np.ndarray, np.ndarray, int | None]:
    """The AVF estimator's curve on a grid whose horizon grows 4× at a time until the curve settles below δ.

    Returns the grid, the curve and the episodes to 95 % (None if not reached by ``t_cap``).
    """
    t_avf = min(1024, t_cap)
    while True:
        ts_avf = grid(t_avf, points)
        avf = avf_curve(pool, scores, ts_avf, trials, seed, alpha=alpha)
        need = episodes_needed(ts_avf, avf)
        if (need is not None and avf[-1] < DELTA / 2) or t_avf >= t_cap:
            return ts_avf, avf, need
        t_avf = min(4 * t_avf, t_cap)


def agent_curves(
    agent: AgentPool, trials: int, seed: int, points: int = 40, alphas: tuple[float, ...] = SENSITIVITY_ALPHAS
) -> dict[str, Any]:
    """Both curves and the episodes each needs for one agent, and the AVF's episodes at the other ``alphas``."""
    p = agent.p
    ts = grid(int(np.ceil(30 / p)), points)
    vmc = vmc_curve(agent.pool, ts, trials, seed)
    exact = vmc_exact(p, ts)
    assert agent.scores is not None
    ts_avf, avf, need = avf_episodes(agent.pool, agent.scores, int(ts[-1]), trials, seed, points)
    sensitivity: dict[str, int | None] = {str(ALPHA): need}
    for alpha in alphas:
        sensitivity[str(alpha)] = avf_episodes(agent.pool, agent.scores, int(ts[-1]), trials, seed, points, alpha)[2]
    vmc_need, exact_need = episodes_needed(ts, vmc), episodes_needed(ts, exact)
    return {
        "agent": agent.name,
        "progress": agent.info["progress"],
        "p": p,
        "pool_episodes": len(agent.pool),
        "pool_failures": agent.pool.failures,
        "trials": trials,
        "seed": seed,
        "vmc": {"episodes": ts.tolist(), "outside": vmc.tolist(), "exact": exact.tolist()},
        "avf": {"episodes": ts_avf.tolist(), "outside": avf.tolist()},
        "vmc_episodes_to_95": vmc_need,
        "vmc_exact_episodes_to_95": exact_need,
        "avf_episodes_to_95": need,
        "ratio": (vmc_need / need) if (vmc_need and need) else None,
        "avf_episodes_to_95_by_alpha": sensitivity,
    }


def plot(domain: str, rows: list[dict[str, Any]], path: Path) -> None:
    """Figure 1: P(estimate ∉ (p/3, 3p)) against episodes, one panel per agent, error bars of 2 s.e."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(rows))
    nrows = -(-len(rows) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 3.3 * nrows), squeeze=False, sharey=True)
    flat = axes.ravel()
    for ax in flat[len(rows) :]:
        ax.set_visible(False)
    for ax, r in zip(flat, rows, strict=False):
        for key, label, color in (("vmc", "VMC", "tab:blue"), ("avf", "AVF estimator", "tab:red")):
            ts, y = np.asarray(r[key]["episodes"]), np.asarray(r[key]["outside"])
            err = 2 * np.sqrt(y * (1 - y) / r["trials"])
            ax.errorbar(ts, y, yerr=err, label=label, color=color, marker=".", ms=3, lw=1, capsize=1)
        ax.plot(r["vmc"]["episodes"], r["vmc"]["exact"], "--", color="tab:blue", lw=0.8, label="VMC (exact)")
        ax.axhline(DELTA, color="gray", lw=0.6, ls=":")
        ax.set_xscale("log")
        ax.set_title(f"{r['agent']} (p = {r['p']:.1e})", fontsize=9)
        ax.set_xlabel("episodes")
    for row in axes:
        row[0].set_ylabel("P(p̂ outside (p/3, 3p))")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{domain}: risk estimation ({rows[0]['trials']} trials per point)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def markdown(domain: str, rows: list[dict[str, Any]]) -> str:
    if not rows:
        return f"## {domain}: no pools yet\n"
    lines = [f"## {domain} — risk estimation (3-approximation at 95%, {rows[0]['trials']} trials per point)", "",
             "| agent | progress | p | pool N (F) | VMC episodes | VMC exact (binomial) | AVF episodes | ratio "
             "| component-only limit |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:

        def cell(v: int | None, t_max: int) -> str:
            return f"> {t_max}" if v is None else str(v)

        ratio = "—" if r["ratio"] is None else f"{r['ratio']:.1f}"
        limit = r.get("component_only_limit")
        limit_cell = "—" if limit is None else f"{limit:.1f}"
        lines.append(
            f"| {r['agent']} | {r['progress']:.2f} | {r['p']:.2e} | {r['pool_episodes']} ({r['pool_failures']}) | "
            f"{cell(r['vmc_episodes_to_95'], r['vmc']['episodes'][-1])} | "
            f"{cell(r['vmc_exact_episodes_to_95'], r['vmc']['episodes'][-1])} | "
            f"{cell(r['avf_episodes_to_95'], r['avf']['episodes'][-1])} | {ratio} | {limit_cell} |"
        )
    lines += ["", "ratio: VMC episodes / AVF episodes. Component-only limit: the variance ratio an importance "
              "sampler reaches at best when its proposal knows only which P_X component x came from "
              "(`strata.py`); a ratio above it means the AVF tells failing from safe x within a "
              "component."]  # fmt: skip
    alphas = sorted(rows[0].get("avf_episodes_to_95_by_alpha", {}), key=float)
    if alphas:
        lines += ["", "Sensitivity to the proposal's exponent α (q ∝ f^α; AVF episodes to 95 %, and VMC / AVF):", "",
                  "| agent | " + " | ".join(f"α = {a}" for a in alphas) + " |",
                  "|---|" + "---|" * len(alphas)]  # fmt: skip
        for r in rows:
            cells = []
            for a in alphas:
                n = r["avf_episodes_to_95_by_alpha"][a]
                vmc = r["vmc_episodes_to_95"]
                cells.append(f"> {r['vmc']['episodes'][-1]}" if n is None else
                             f"{n} ({vmc / n:.1f})" if vmc else str(n))  # fmt: skip
            lines.append(f"| {r['agent']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run(domain_name: str, trials: int = 1000, seed: int = 0, avf_arch: str = "mlp", avf_seed: int = 0,
        agents: list[AgentPool] | None = None) -> dict[str, Any]:  # fmt: skip
    """Risk-estimation curves for every pool of a domain (JSON-able)."""
    domain = get_domain(domain_name)
    agents = load_agents(domain) if agents is None else agents
    rows = []
    for agent in agents:
        if agent.avf is None:
            fit_avf(agent, avf_arch, avf_seed)
        rows.append(agent_curves(agent, trials, seed))
        r = rows[-1]
        need = f"VMC {r['vmc_episodes_to_95']} AVF {r['avf_episodes_to_95']}"
        print(f"[{domain_name}/{agent.name}] p={r['p']:.2e} {need}", flush=True)
    settings = {"trials": trials, "seed": seed, "rho": RHO, "delta": DELTA, "alpha": ALPHA, "floor": FLOOR,
                "normalizer_samples": NORMALIZER_SAMPLES,
                "sensitivity_alphas": list(SENSITIVITY_ALPHAS),
                "avf_arch": avf_arch, "avf_seed": avf_seed}  # fmt: skip
    return {"domain": domain_name, "env_id": domain.env_id, "settings": settings, "agents": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", required=True)
    parser.add_argument("--trials", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--avf-arch", default="mlp", choices=["mlp", "dnd"])
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    result = run(args.domain, args.trials, args.seed, args.avf_arch)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"risk_estimation_{args.domain}.json").write_text(json.dumps(result, indent=2))
    if result["agents"]:
        plot(args.domain, result["agents"], out / f"risk_estimation_{args.domain}.png")
    text = markdown(args.domain, result["agents"])
    (out / f"risk_estimation_{args.domain}.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
