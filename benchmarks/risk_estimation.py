"""Risk estimation on outcome pools: the paper's Figure 1, by lookup.

For each agent with a pool (P_X := uniform over it, so the true p is the pool's failure fraction):
the probability that an estimate p̂ from T episodes falls outside (p/3, 3p), against T, for the
library's own estimators run on the pool as sampler and evaluator (``estimator.run(pool.sample,
pool.evaluate, ...)``, :mod:`advgym.engine.sampling`):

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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness.agent_pools import AgentPool, fitted, load_agents
from harness.agents import RESULTS, get_domain
from harness.curves import (
    ALPHA,
    DELTA,
    FLOOR,
    NORMALIZER_SAMPLES,
    RHO,
    SWEEP_POINTS_PER_DECADE,
    avf_episodes,
    crossing,
    episodes_needed,
    grid,
    outside,
    sweep_grid,
    trial_estimates,
    vmc_curve,
    vmc_exact,
    vmc_exact_every_t,
)
from harness.outcome_pool import refused_in_one_line

from advgym.estimation import AVFEstimator, Seam, VMCEstimator

SENSITIVITY_ALPHAS = (0.25, 1.0)
"""The AVF estimator is also replayed with these α (the headline uses the paper's ½)."""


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


RHOS = (1.5, 2.0, 3.0, 5.0)
"""The ρ of the sweep (the paper's appendix reports ρ-approximations beside ρ = 3)."""


def add_exact_every_t(result: dict[str, Any]) -> dict[str, Any]:
    """Add :func:`vmc_exact_every_t` (and its ratio to the AVF estimator's crossing) to every ρ of a sweep."""
    for row in result["agents"]:
        for rho, x in row["rho"].items():
            every = vmc_exact_every_t(row["p"], row["episodes"][-1], float(rho))
            x["episodes_to_95"]["vmc_exact_every_t"] = every
            avf = x["episodes_to_95"]["avf"]
            x["ratio_exact_every_t"] = every / avf if every and avf else None
    return result


def sweep_agent(agent: AgentPool, trials: int, seed: int = 0) -> dict[str, Any]:
    """P(p̂ ∉ (p/ρ, ρp)) on one grid for VMC (replayed and exact) and the AVF estimator, every ρ of ``RHOS``.

    VMC's trials run the whole grid. The AVF estimator's run to a prefix of the same grid whose end
    grows 4× at a time (from 1024) until its ρ = 1.5 curve has settled below δ/2 (or the grid ends);
    past that prefix its curve is not drawn. Crossings are interpolated (:func:`crossing`).
    """
    p, pool = agent.p, agent.pool
    ts = sweep_grid(p)
    assert agent.scores is not None
    vmc = VMCEstimator()
    seam = Seam(pool.sample, pool.evaluate)
    vmc_p = trial_estimates(lambda t_max, s: vmc.run(seam, episodes=t_max, seed=s), ts, trials, seed)
    estimator = AVFEstimator(None, alpha=ALPHA, floor=FLOOR, normalizer_samples=NORMALIZER_SAMPLES)
    score = pool.scorer(agent.scores)

    def avf_run(t_max: int, s: int) -> Any:
        return estimator.run(Seam(pool.sample, pool.evaluate, score=score), episodes=t_max, seed=s)

    horizon = 1024
    while True:
        ts_avf = ts[ts <= horizon] if horizon < ts[-1] else ts
        avf_p = trial_estimates(avf_run, ts_avf, trials, seed)
        hardest = outside(avf_p, p, min(RHOS)).mean(axis=0)
        if (crossing(ts_avf, hardest) is not None and hardest[-1] < DELTA / 2) or len(ts_avf) == len(ts):
            break
        horizon *= 4
    by_rho: dict[str, Any] = {}
    for rho in RHOS:
        curves = {"vmc": outside(vmc_p, p, rho).mean(axis=0), "vmc_exact": vmc_exact(p, ts, rho),
                  "avf": outside(avf_p, p, rho).mean(axis=0)}  # fmt: skip
        need = {"vmc": crossing(ts, curves["vmc"]), "vmc_exact": crossing(ts, curves["vmc_exact"]),
                "avf": crossing(ts_avf, curves["avf"])}  # fmt: skip
        by_rho[str(rho)] = {
            "outside": {k: v.tolist() for k, v in curves.items()},
            "episodes_to_95": need,
            "ratio": need["vmc"] / need["avf"] if need["vmc"] and need["avf"] else None,
            "ratio_exact": need["vmc_exact"] / need["avf"] if need["vmc_exact"] and need["avf"] else None,
        }
    return {"agent": agent.name, "progress": agent.info["progress"], "p": p, "pool_episodes": len(pool),
            "pool_failures": pool.failures, "trials": trials, "seed": seed, "episodes": ts.tolist(),
            "avf_episodes": ts_avf.tolist(), "rho": by_rho}  # fmt: skip


def sweep_markdown(domain: str, rows: list[dict[str, Any]]) -> str:
    """Episodes to a ρ-approximation at 95 % for every ρ, both estimators read on one grid."""
    if not rows:
        return f"## {domain}: no pools yet\n"

    def cell(v: float | None, t_max: int) -> str:
        return f"> {t_max:,}" if v is None else f"{v:,.0f}"

    lines = [f"## {domain} — episodes to a ρ-approximation at 95 % (one grid, {rows[0]['trials']} trials per point)",
             "", "| agent | p | ρ | VMC replayed | VMC exact (binomial) | VMC exact, every T | AVF estimator "
             "| ratio (replayed) | ratio (exact) | ratio (exact, every T) |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        for rho in RHOS:
            x = r["rho"][str(rho)]
            need = x["episodes_to_95"]
            ratio = "—" if x["ratio"] is None else f"{x['ratio']:.1f}"
            ratio_exact = "—" if x["ratio_exact"] is None else f"{x['ratio_exact']:.1f}"
            every = x.get("ratio_exact_every_t")
            lines.append(f"| {r['agent']} | {r['p']:.2e} | {rho:g} | {cell(need['vmc'], r['episodes'][-1])} | "
                         f"{cell(need['vmc_exact'], r['episodes'][-1])} | "
                         f"{cell(need.get('vmc_exact_every_t'), r['episodes'][-1])} | "
                         f"{cell(need['avf'], r['avf_episodes'][-1])} | {ratio} | {ratio_exact} | "
                         f"{'—' if every is None else f'{every:.1f}'} |")  # fmt: skip
    lines += ["", f"Episodes to 95 %: the T from which on P(p̂ ∉ (p/ρ, ρp)) < 5 %, interpolated in log T on one grid "
              f"({SWEEP_POINTS_PER_DECADE} points a decade, 10 to 100/p) for both estimators "
              "(`curves.crossing`); 'every T': VMC's exact curve read at every T from 1 on, one past its "
              "last point at or above 5 % (its curve is not monotone, and a grid can miss its last excursion). "
              "AVF estimator: α = ½, floor 0.1, its own pilot, rejection sampler and Ẑ; its trials run to a prefix of "
              f"the grid ('> T': not reached by its end). With {rows[0]['trials']} trials a point near 5 % is known "
              f"to ±{100 * np.sqrt(DELTA * (1 - DELTA) / rows[0]['trials']):.1f} % (one s.d.)."]  # fmt: skip
    return "\n".join(lines) + "\n"


def run_sweep(domain_name: str, trials: int = 1000, seed: int = 0, avf_arch: str = "mlp", avf_seed: int = 0,
              agents: list[AgentPool] | None = None) -> dict[str, Any]:  # fmt: skip
    """The ρ sweep for every pool of a domain (JSON-able)."""
    domain = get_domain(domain_name)
    agents = load_agents(domain) if agents is None else agents
    rows = []
    for agent in fitted(agents, avf_arch, avf_seed):
        rows.append(sweep_agent(agent, trials, seed))
        need = rows[-1]["rho"]["3.0"]["episodes_to_95"]
        print(f"[{domain_name}/{agent.name}] ρ = 3: VMC {need['vmc']} AVF {need['avf']}", flush=True)
    settings = {"trials": trials, "seed": seed, "rhos": list(RHOS), "delta": DELTA, "alpha": ALPHA, "floor": FLOOR,
                "normalizer_samples": NORMALIZER_SAMPLES, "points_per_decade": SWEEP_POINTS_PER_DECADE,
                "avf_arch": avf_arch, "avf_seed": avf_seed}  # fmt: skip
    return {"domain": domain_name, "env_id": domain.env_id, "settings": settings, "agents": rows}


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
    for agent in fitted(agents, avf_arch, avf_seed):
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
    parser.add_argument("--sweep", action="store_true",
                        help="only the ρ sweep on one grid (results/risk_sweep_<domain>.{md,json})")  # fmt: skip
    args = parser.parse_args(argv)
    if args.sweep:
        sweep = add_exact_every_t(run_sweep(args.domain, args.trials, args.seed, args.avf_arch))
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / f"risk_sweep_{args.domain}.json").write_text(json.dumps(sweep, indent=2))
        text = sweep_markdown(args.domain, sweep["agents"])
        (out / f"risk_sweep_{args.domain}.md").write_text(text)
        print(text)
        return 0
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
    raise SystemExit(refused_in_one_line(main))
