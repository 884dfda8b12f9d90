"""The rare regime: failure search and estimation as the hard share of P_X falls (5 %, 1 %, 0.2 %).

Every domain's P_X mixes a benign component with a hard one (``hard_fraction``, default 5 % for
CartPole and highway, 1 % for the humanoid). For each final agent in ``agents.RARE`` there is one
outcome pool per component (``<agent>@hard``: ``hard_fraction=1``, ``<agent>@benign``:
``hard_fraction=0``; ``build_pool.py --domain D --rare``), so P_X at any hard fraction h is exactly
the :class:`~outcome_pool.MixturePool` of the two with weights (h, 1 - h), and p(h) = h·p_hard +
(1 - h)·p_benign. The same episodes give every row; as h falls the agent fails more rarely and the
failures that remain are the benign ones.

Per agent and h, with the library's own methods on the mixture as sampler and evaluator:

* p(h), with a 95 % interval from the components' 97.5 % Clopper–Pearson intervals (Bonferroni);
  1/p is VMC's expected episodes to the first failure and the most any search can gain;
* failure search: the AVF adversary (``AVFAdversary``, n candidates per step, each pool entry at
  most once per search) fitted on the agent's training data only, mean episodes to the first
  failure over ``--searches`` search seeds (± s.e. over seeds on the fixed pools); the factor is
  (1/p) / mean;
* estimation: episodes until P(p̂ ∉ (p/3, 3p)) < 5 % for VMC (exact binomial) and for the AVF
  estimator (``AVFEstimator``, α = ½, over ``--trials`` runs; the grid of
  ``curves.avf_episodes``), their ratio, and the component-only limit
  (``strata.component_table``'s variance ratio, over the highway's three hard kinds separately).

    python benchmarks/rare_regime.py --domain highway   # writes results/rare_regime_highway.{json,md}
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import strata
from harness import pool_components
from harness.agents import RARE, REPO, RESULTS, agent_info, pool_dir, training_data
from harness.curves import avf_episodes, episodes_needed, grid, vmc_exact
from harness.designs import DESIGNS, design_row
from harness.outcome_pool import MixturePool, OutcomePool

from advgym import AVFAdversary
from advgym.avf.trainer import AVFTrainer, roc_auc

FRACTIONS = (0.05, 0.01, 0.002)
N_CANDIDATES = (100, 1000)
"""n of the AVF adversary, candidates per search step: the headline n = 100 and 10× that. At a hard
fraction h a step sees about n·h hard candidates, so the rarer the hard share, the more a larger n helps."""


def component_limit(mixture: MixturePool, hard_labels: np.ndarray) -> float | None:
    """The component-only limit of the mixture, with the hard pool split into its own kinds."""
    benign = mixture.pools[1]
    labels = np.concatenate([hard_labels, np.full(len(benign), "benign", dtype=object)])
    share = mixture.entry_probability
    members = [labels == kind for kind in set(labels)]
    shares = np.array([share[member].sum() for member in members])
    rates = np.array([mixture.failure[member].mean() for member in members])
    return strata.component_only_limit(shares, rates)


def search_cost(mixture: MixturePool, scores: np.ndarray, seeds: range, n: int) -> dict[str, Any]:
    """Mean episodes to the first failure of the AVF adversary (n candidates) on the mixture, over ``seeds``."""
    adversary = AVFAdversary(None, n_candidates=n)
    score = mixture.scorer(scores)
    episodes = []
    for seed in seeds:
        seam = mixture.search_seam()
        result = adversary.run(seam.sample, seam.evaluate, max_episodes=len(mixture), seed=seed, score=score,
                               lookahead=1)  # fmt: skip
        episodes.append(result.episodes)
    e = np.asarray(episodes, dtype=np.float64)
    return {"n_candidates": n, "mean": float(e.mean()), "std_error": float(e.std(ddof=1) / np.sqrt(len(e))),
            "median": float(np.median(e)), "searches": len(e)}  # fmt: skip


BENIGN = {"cartpole": "nominal", "highway": "benign", "humanoid": "nominal"}
"""The name ``sample_components`` gives each domain's benign component."""


def _concat(parts: list[OutcomePool]) -> OutcomePool:
    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(p, name) for p in parts])

    return OutcomePool(cat("x"), cat("seed"), cat("failure"), cat("episode_return"), cat("length"), cat("index"),
                       meta=parts[0].meta, wall_time_s=sum(p.wall_time_s for p in parts))  # fmt: skip


def _subset(pool: OutcomePool, keep: np.ndarray) -> OutcomePool:
    return OutcomePool(pool.x[keep], pool.seed[keep], pool.failure[keep], pool.episode_return[keep],
                       pool.length[keep], pool.index[keep], meta=pool.meta)  # fmt: skip


def component_pools(domain: str, prefix: str) -> tuple[OutcomePool, np.ndarray, OutcomePool, list[str]] | None:
    """The final agent's episodes under each component: (hard pool, its kinds, benign pool, the sources).

    Two sources, both i.i.d. draws from the component, so they are concatenated: the agent's
    default-P_X pool (``<prefix>-final``) split by the component each x was drawn from
    (``pool_components.components``), and its per-component pools (``<prefix>-final@hard``, ``@benign``).
    """
    hard_parts, kinds, benign_parts, sources = [], [], [], []
    default = pool_dir(domain, f"{prefix}-final")
    if (default / "meta.json").is_file():
        pool = OutcomePool.load(default)
        labels = pool_components.components(pool)
        benign = labels == BENIGN[domain]
        hard_parts.append(_subset(pool, ~benign))
        kinds.append(labels[~benign])
        benign_parts.append(_subset(pool, benign))
        sources.append(f"{prefix}-final (split)")
    for component, parts in (("hard", hard_parts), ("benign", benign_parts)):
        directory = pool_dir(domain, f"{prefix}-final@{component}")
        if (directory / "meta.json").is_file():
            pool = OutcomePool.load(directory)
            parts.append(pool)
            if component == "hard":
                kinds.append(pool_components.components(pool))
            sources.append(f"{prefix}-final@{component}")
    if not hard_parts or not benign_parts:
        return None
    return _concat(hard_parts), np.concatenate(kinds), _concat(benign_parts), sources


def adaptive_row(
    mixture: MixturePool, scores: np.ndarray, hard_labels: np.ndarray, vmc_need: int, trials: int
) -> dict[str, Any]:
    """Episodes to a 3-approximation of the stratified, staged ``AdaptiveAVFEstimator`` (its defaults) on the mixture.

    ``designs.design_row``'s walk over T (each T its own ``trials`` runs), from VMC's
    episodes / 10 up to 4× them; the components are the highway's hard kinds (or the wide box) and the benign one.
    """
    labels = np.concatenate([hard_labels.astype(str), np.full(len(mixture.pools[1]), "benign")])
    agent = SimpleNamespace(pool=mixture, p=mixture.p, scores=scores)
    start = time.perf_counter()
    row = design_row(agent, labels, DESIGNS["stratified+staged"], max(vmc_need // 10, 10), trials, 0,  # type: ignore[arg-type]
                     t_cap=4 * vmc_need)  # fmt: skip
    need = row["episodes_to_95"]
    return {"episodes_to_95": need, "episodes_to_95_range": row["episodes_to_95_range"],
            "ratio": vmc_need / need if need else None, "seconds": time.perf_counter() - start,
            "points": row["points"]}  # fmt: skip


def agent_rows(
    domain: str, prefix: str, policy: str, trials: int, searches: int, adaptive: bool = False
) -> dict[str, Any] | None:
    found = component_pools(domain, prefix)
    if found is None:
        return None
    hard, hard_labels, benign, sources = found
    info = agent_info(policy)
    train = training_data(info)
    start = time.perf_counter()
    avf = AVFTrainer("mlp", seed=0).fit(train)
    fit_seconds = time.perf_counter() - start
    theta = np.array([1.0, 0.0])
    scores = np.concatenate([avf.predict(hard.x, theta), avf.predict(benign.x, theta)]).astype(np.float64)
    out: dict[str, Any] = {
        "domain": domain,
        "agent": f"{prefix}-final",
        "policy": info["policy"],
        "sources": sources,
        "pools": {"hard": hard.summary(), "benign": benign.summary()},
        "avf": {
            "fit_seconds": fit_seconds,
            "training_episodes": len(train),
            "auc_hard": roc_auc(hard.failure, scores[: len(hard)]) if 0 < hard.failures < len(hard) else None,
            "auc_benign": roc_auc(benign.failure, scores[len(hard) :]) if benign.failures else None,
        },
        "rows": [],
    }
    for h in FRACTIONS:
        mixture = MixturePool([hard, benign], [h, 1 - h])
        p = mixture.p
        low, high = mixture.interval()
        row: dict[str, Any] = {"hard_fraction": h, "p": p, "p_ci95": [low, high], "limit": 1 / p if p > 0 else None}
        if p > 0:
            row["avf_search"] = [search_cost(mixture, scores, range(searches), n) for n in N_CANDIDATES]
            row["search_factor"] = [(1 / p) / s["mean"] for s in row["avf_search"]]
            ts = grid(int(np.ceil(30 / p)), 40)
            vmc_need = episodes_needed(ts, vmc_exact(p, ts))
            _, _, avf_need = avf_episodes(mixture, scores, int(ts[-1]), trials, seed=0, points=40)  # type: ignore[arg-type]
            row.update({"vmc_episodes_to_95": vmc_need, "avf_episodes_to_95": avf_need, "trials": trials,
                        "estimation_ratio": vmc_need / avf_need if (vmc_need and avf_need) else None,
                        "component_only_limit": component_limit(mixture, hard_labels)})  # fmt: skip
            if adaptive and vmc_need:
                row["adaptive"] = adaptive_row(mixture, scores, hard_labels, vmc_need, trials)
        out["rows"].append(row)
        print(f"[{domain} {out['agent']}] h = {h:g}: {_summary(row)}", flush=True)
    return out


def _summary(row: dict[str, Any]) -> str:
    if row["p"] == 0:
        return "p = 0 on these pools"
    ratio = "not reached" if row["estimation_ratio"] is None else f"{row['estimation_ratio']:.1f}×"
    limit = "—" if row["component_only_limit"] is None else f"{row['component_only_limit']:.1f}×"
    search = "; ".join(f"n = {s['n_candidates']}: {s['mean']:.1f} ± {s['std_error']:.1f} episodes ({f:.0f}×)"
                       for s, f in zip(row["avf_search"], row["search_factor"], strict=True))  # fmt: skip
    return (f"p = {row['p']:.2e} [{row['p_ci95'][0]:.2e}, {row['p_ci95'][1]:.2e}], 1/p = {row['limit']:.0f}; "
            f"AVF search {search}; "
            f"estimation VMC {row['vmc_episodes_to_95']} / AVF {row['avf_episodes_to_95']} = {ratio} "
            f"(component-only limit {limit})")  # fmt: skip


def markdown(results: list[dict[str, Any]], command: str) -> str:
    lines = [
        "# The rare regime: search and estimation as the hard share of P_X falls",
        "",
        f"`{command}` (`benchmarks/rare_regime.py`). P_X(h) = h · hard component + (1 − h) · benign component, "
        "from one outcome pool per component of each final agent; p(h) exact on the pools, 95 % interval from the "
        "components' Clopper–Pearson intervals. Search: the AVF adversary (n = 100 and 1000 candidates per step), "
        "mean "
        "episodes to the first failure ± s.e. over search seeds on these fixed pools; factor = (1/p)/mean, bounded "
        "by 1/p. Estimation: episodes until P(p̂ ∉ (p/3, 3p)) < 5 %, VMC exact, AVF estimator (α = ½) over the "
        "trials given; adaptive: `AdaptiveAVFEstimator` (stratified by component, two stages, α from the first; "
        "with `--adaptive`), each T its own trials, with a bootstrap range over them; component-only limit: what a "
        "proposal that only knows the component can reach.",
        "",
        "| domain | agent | pools: hard / benign (failures/episodes) | AVF AUC hard / benign | hard fraction "
        "| p [95 % CI] | 1/p | AVF search episodes, n = 100 · 1000 | search factor, n = 100 · 1000 "
        "| VMC / AVF episodes to 3-approx | ratio | adaptive (stratified, staged): episodes [bootstrap], ratio "
        "| component-only limit |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        ph, pb = r["pools"]["hard"], r["pools"]["benign"]
        pools = f"{ph['failures']}/{ph['episodes']} · {pb['failures']}/{pb['episodes']}"
        auc = " / ".join("—" if a is None else f"{a:.2f}" for a in (r["avf"]["auc_hard"], r["avf"]["auc_benign"]))
        for row in r["rows"]:
            head = f"| {r['domain']} | {r['agent']} | {pools} | {auc} | {row['hard_fraction']:.1%} "
            if row["p"] == 0:
                lines.append(head + "| 0 | — | — | — | — | — | — | — |")
                continue
            search = " · ".join(f"{s['mean']:.1f} ± {s['std_error']:.1f}" for s in row["avf_search"])
            factor = " · ".join(f"{f:,.0f}×" for f in row["search_factor"])
            ratio = "not reached" if row["estimation_ratio"] is None else f"{row['estimation_ratio']:.1f}×"
            limit = row["component_only_limit"]
            adaptive = "—"
            if "adaptive" in row:
                a = row["adaptive"]
                adaptive = (f"{a['episodes_to_95'] or 'not reached'} [{a['episodes_to_95_range'][0]:.0f}, "
                            f"{a['episodes_to_95_range'][1]:.0f}], "
                            + ("—" if a["ratio"] is None else f"{a['ratio']:.1f}×"))  # fmt: skip
            lines.append(
                head + f"| {row['p']:.2e} [{row['p_ci95'][0]:.1e}, {row['p_ci95'][1]:.1e}] | {row['limit']:,.0f} "
                f"| {search} ({row['avf_search'][0]['searches']} searches each) | {factor} "
                f"| {row['vmc_episodes_to_95']:,} / {row['avf_episodes_to_95'] or '—'} ({row['trials']} trials) "
                f"| {ratio} | {adaptive} | {'—' if limit is None else f'{limit:.1f}×'} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", action="append", choices=sorted(RARE), help="(repeatable; default: all)")
    parser.add_argument("--trials", type=int, default=200, help="AVF estimator runs per curve")
    parser.add_argument("--searches", type=int, default=200, help="search seeds per hard fraction")
    parser.add_argument(
        "--adaptive", action="store_true", help="also the stratified, staged AdaptiveAVFEstimator (slower)"
    )
    parser.add_argument("--out", default=str(RESULTS), help="directory for rare_regime_DOMAIN.json and .md")
    args = parser.parse_args(argv)
    for domain in args.domain or sorted(RARE):
        results = []
        finals = {a.name.split("@")[0]: a.policy for a in RARE[domain]}  # prefix-final -> policy, in order
        for name, policy in finals.items():
            if not (REPO / policy).is_file():
                print(f"[{domain} {name}] skipped: {policy} does not exist")
                continue
            row = agent_rows(domain, name.removesuffix("-final"), policy, args.trials, args.searches, args.adaptive)
            if row is None:
                print(f"[{domain} {name}] skipped: a component has no pool (build_pool.py --domain {domain} --rare)")
                continue
            results.append(row)
        if not results:
            continue
        command = (
            f"python benchmarks/rare_regime.py --domain {domain} --trials {args.trials} --searches {args.searches}"
        )
        out = Path(args.out) / f"rare_regime_{domain}"
        out.with_suffix(".json").write_text(json.dumps(results, indent=1))
        out.with_suffix(".md").write_text(markdown(results, command))
        print(f"wrote {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
