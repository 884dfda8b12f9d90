"""advgym beside the peer methods, on outcome pools: episodes to a first failure and to a 3-approximation at 95 %.

Per final agent with a pool that records robustness (``pool_robustness.py``), on the same pool as
sampler and evaluator for every method (P_X := uniform over the pool, p exact), with the same
trial seeds (trial t uses seed t for every method):

* VMC — exact (geometric 1/p to a first failure; binomial misses of (p/3, 3p));
* AVF — the AVF adversary (n candidates, exact on the pool with its bootstrap range,
  ``pool_stats.search_summary``) and :class:`advgym.AVFEstimator` (α = ½);
* adaptive AVF — :class:`advgym.AdaptiveAVFEstimator` (its defaults; estimation only);
* CEM — :class:`advgym.estimation.peers.cross_entropy.CrossEntropyEstimator` from P_X;
* hybrid — the same started from the AVF's proposal (``score=``);
* AMS — :class:`advgym.estimation.peers.splitting.SplittingEstimator`, splitting on initial conditions.

The peer methods move in the pool's :class:`advgym.estimation.peers.space.FiniteSpace` (x Gaussianised by
rank; the kernel a k-nearest-neighbour Metropolis move). Episodes to a first failure of a peer: the
mean over ``--trials`` runs (each run's budget ``--search-budget``; a run without a failure counts
as that budget, so the mean is then a lower bound, marked ≥), with a bootstrap 95 % range over the
runs; CE searches with stages of 100 episodes, splitting with 100 particles. Episodes to a
3-approximation at 95 %: T walks a grid of ratio 1.5 upwards from 100 until
P(p̂ ∉ (p/3, 3p)) < 5 % over ``--trials`` runs at three points in a row (or the cap); the answer is the smallest
T from which every larger evaluated T is below 5 %, with the 2.5-97.5 % range over 200 bootstrap
resamples of each T's trials (``designs.bootstrap_range``). AMS has no budget knob: its
grid is the particle count (×1.5 from 20) and its T is the mean episodes it used there.

Synthetic-v0 (p ≈ 1.0e-3) enters through a pool of its own episodes built here (the oracle f* as the
"AVF"), CartPole, highway and the stock InvertedDoublePendulum (``idp``) through their committed pools.

    nice -n 10 python benchmarks/peers.py --domain synthetic --domain cartpole --trials 100
    python benchmarks/peers.py --domain cartpole --trials 30 --method avf-adaptive   # one method again

The results (``--out``, default ``benchmarks/results/peers.{json,md}``) are merged: a run replaces
the rows of the domains it runs (with ``--method``, only those methods' entries) and keeps the rest,
and each command is recorded in the JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness.agent_pools import fitted, load_agents, relative
from harness.agents import RESULTS, get_domain
from harness.curves import DELTA, NORMALIZER_SAMPLES, outside, vmc_exact
from harness.designs import bootstrap_range, needed
from harness.outcome_pool import refused_in_one_line
from harness.pool_stats import percentile_range, search_summary
from harness.search_costs import candidates_for

from advgym.data.dataset import FailureDataset, atomic_write_bytes, atomic_write_json
from advgym.engine.envs import EnvSpec, get_initial_condition_wrapper
from advgym.engine.episode import episode_seeds
from advgym.engine.rollout import run_episodes
from advgym.estimation import (
    AdaptiveAVFEstimator,
    AVFEstimator,
    CrossEntropyEstimator,
    FiniteSpace,
    Seam,
    SplittingEstimator,
)
from advgym.estimation.peers import GaussianMixture

STEP = 1.5
METHODS = ("vmc", "cem", "cem+avf", "ams", "avf", "avf-adaptive")
AVF_METHODS = ("vmc", "cem+avf", "avf", "avf-adaptive")
"""With ``--avf-data``: VMC, for reference, and the methods that use the AVF."""


class CrossEntropy(CrossEntropyEstimator):
    """The library's cross-entropy estimator, its hybrid start g_0 fitted once per (space, AVF, seed).

    g_0 depends on neither the budget nor the stage size (it is fitted to P_X draws from its own stream,
    ``[seed, 43]``), and fitting it (EM on 20,000 draws) is most of a hybrid run's time on a pool; every
    trial t at every budget uses seed t, so the fit is the same each time and is kept (the same numbers).
    """

    _starts: ClassVar[dict[tuple[Any, ...], GaussianMixture]] = {}

    def start(self, space: Any, score: Any, seed: int) -> GaussianMixture:
        if score is None:
            return super().start(space, score, seed)
        key = (space, score, seed, self.start_samples, self.alpha, self.components, self.inflation)
        if key not in self._starts:  # keyed by the objects, which the dict keeps alive (no id() reuse)
            self._starts[key] = super().start(space, score, seed)
        return self._starts[key]


class Target:
    """One agent under test: its pool arrays, p, the AVF's scores per entry, and the seam pieces."""

    def __init__(self, domain: str, name: str, x: np.ndarray, failure: np.ndarray, robustness: np.ndarray,
                 scores: np.ndarray, labels: np.ndarray) -> None:  # fmt: skip
        self.domain, self.name = domain, name
        self.x, self.failure, self.robustness, self.scores = x, failure, robustness, scores
        self.labels = np.asarray(labels).astype(str)
        self.p = float(failure.mean())
        self.space = FiniteSpace(x)
        self.n = len(failure)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.integers(self.n, size=n)

    def evaluate(self, items: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        return self.failure[np.asarray(items, dtype=np.int64)]

    def evaluate_robustness(self, items: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        rows = np.asarray(items, dtype=np.int64)
        out = np.empty(len(rows), dtype=[("failure", bool), ("robustness", np.float64)])
        out["failure"], out["robustness"] = self.failure[rows], self.robustness[rows]
        return out

    def score(self, items: np.ndarray) -> np.ndarray:
        return self.scores[np.asarray(items, dtype=np.int64)]

    def sample_components(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        items = self.sample(n, rng)
        return items, self.labels[items]


def synthetic_target(episodes: int, seed: int = 0) -> Target:
    """A pool of ``episodes`` Synthetic-v0 episodes (default scenario, the agent of action 0), run here."""
    from advgym.wrappers.synthetic import ConstantActionPolicy

    env = EnvSpec("advgym/Synthetic-v0").make()
    wrapper = get_initial_condition_wrapper(env)
    x = wrapper.sample_initial_conditions(episodes, np.random.default_rng([seed, 7]))
    outcomes = run_episodes(ConstantActionPolicy(0), env, x, episode_seeds(seed, episodes), workers=1, progress=False)
    c = np.array([o.failure for o in outcomes])
    r = np.array([o.robustness for o in outcomes], dtype=np.float64)
    return Target("synthetic", "action0", x, c, r, wrapper.failure_probability(x), np.full(episodes, "P_X"))


def pool_targets(domain_name: str, avf_data: FailureDataset | None = None, label: str = "") -> list[Target]:
    """The domain's final agents whose pools record robustness, with their AVFs fitted (``harness``).

    ``avf_data``: fit every agent's AVF on this dataset in place of its run's training data; each target is
    then named ``<agent>, AVF on <label>``.
    """
    from harness.pool_components import components

    agents = [a for a in load_agents(get_domain(domain_name)) if a.name.endswith("final")]
    agents = [a for a in agents if a.pool.robustness is not None]
    if avf_data is not None:
        for agent in agents:
            agent.train = avf_data
    out = []
    for agent in fitted(agents):
        assert agent.scores is not None and agent.pool.robustness is not None
        labels = components(agent.pool)
        name = agent.name if avf_data is None else f"{agent.name}, AVF on {label}"
        out.append(Target(domain_name, name, agent.pool.x, agent.pool.failure, agent.pool.robustness,
                          agent.scores, labels))  # fmt: skip
    return out


# -- one estimate ----------------------------------------------------------------------------------
def run_estimate(method: str, target: Target, t: int, seed: int) -> tuple[float, int]:
    """(p̂, episodes used) of one run of ``method`` at budget ``t`` (AMS: ``t`` particles)."""
    if method == "avf":
        est = AVFEstimator(None, normalizer_samples=NORMALIZER_SAMPLES)
        e = est.run(Seam(target.sample, target.evaluate, score=target.score), episodes=t, seed=seed).estimate
    elif method == "avf-adaptive":
        est = AdaptiveAVFEstimator(None, normalizer_samples=NORMALIZER_SAMPLES)
        e = est.run(
            Seam(target.sample, target.evaluate, score=target.score, sample_components=target.sample_components),
            episodes=t,
            seed=seed,
        ).estimate
    elif method in ("cem", "cem+avf"):
        score = target.score if method == "cem+avf" else None
        e = (
            CrossEntropy()
            .run(Seam(None, target.evaluate_robustness, space=target.space, score=score), episodes=t, seed=seed)
            .estimate
        )
    elif method == "ams":
        e = (
            SplittingEstimator(particles=t)
            .run(Seam(None, target.evaluate_robustness, space=target.space), seed=seed)
            .estimate
        )
    else:
        raise ValueError(method)
    return e.p, e.episodes


def estimation_row(method: str, target: Target, trials: int, t_cap: int) -> dict[str, Any]:
    """Walk the grid (see the module docstring) and read the episodes to a 3-approximation at 95 %."""
    if method == "vmc":
        ts = np.unique(np.geomspace(10, 10**7, 400).round().astype(np.int64))
        miss = vmc_exact(target.p, ts)
        return {"episodes_to_95": needed(ts, miss), "episodes_to_95_range": None, "exact": True}
    points = []
    t = 20 if method == "ams" else 100
    below = 0
    while below < 3 and t <= t_cap:
        start = time.perf_counter()
        runs = [run_estimate(method, target, t, s) for s in range(trials)]
        p_hat = np.array([r[0] for r in runs])
        used = float(np.mean([r[1] for r in runs]))
        miss = outside(p_hat, target.p)
        points.append({"knob": t, "episodes": used, "outside": float(miss.mean()),
                       "mean_p_hat_over_p": float(p_hat.mean() / target.p),
                       "seconds": time.perf_counter() - start})  # fmt: skip
        print(
            f"  [{target.domain}/{target.name}] {method} T={t}: {used:.0f} episodes, miss {miss.mean():.3f}", flush=True
        )
        below = below + 1 if miss.mean() < DELTA else 0
        if used > t_cap:
            break
        t = round(t * STEP)
    ts = np.array([q["episodes"] for q in points])
    misses = np.array([q["outside"] for q in points])
    result = needed(ts, misses)
    # the bootstrap on the grid of episodes (AMS: the mean episodes at each particle count)
    summary = [{"episodes": round(q["episodes"]), "outside": q["outside"]} for q in points]
    return {
        "episodes_to_95": None if result is None else round(result),
        "episodes_to_95_range": bootstrap_range(summary, trials, 0),
        "points": points,
    }


def search_row(method: str, target: Target, trials: int, budget: int) -> dict[str, Any]:
    """Episodes to a first failure: exact for VMC and the AVF adversary, measured over ``trials`` runs for the peers."""
    if method == "vmc":
        return {"mean": 1.0 / target.p, "range95": None, "exact": True}
    if method == "avf":
        n = candidates_for(target.n, 1000)
        s = search_summary(target.failure, target.scores, [n], seed=0)["avf"][str(n)]
        return {"mean": s["expected_episodes"], "range95": s["range95"], "n_candidates": n, "exact": True}
    if method == "avf-adaptive":
        return {"mean": None, "range95": None, "note": "an estimator only"}
    firsts = []
    for s in range(trials):
        if method == "ams":
            record = SplittingEstimator(particles=100).run(
                Seam(None, target.evaluate_robustness, space=target.space), seed=s, episodes=budget
            )
        else:
            # Searching, the stages are small (100 episodes; the estimation default grows with the budget).
            record = CrossEntropy(stage_size=100).run(
                Seam(
                    None,
                    target.evaluate_robustness,
                    space=target.space,
                    score=target.score if method == "cem+avf" else None,
                ),
                episodes=budget,
                seed=s,
            )
        firsts.append(record.first_failure or min(budget, len(record.failure)))
    values = np.array(firsts, dtype=np.float64)
    rng = np.random.default_rng(0)
    boot = [rng.choice(values, size=len(values)).mean() for _ in range(1000)]
    return {"mean": float(values.mean()), "median": float(np.median(values)),
            "range95": percentile_range(np.array(boot)),
            "censored": int(sum(1 for f in firsts if f >= budget)), "runs": trials}  # fmt: skip


def _fmt(v: float | None) -> str:
    if v is None:
        return "—"
    if not np.isfinite(v):
        return "∞"
    return f"{v:,.0f}"


def _rng(r: list[float] | None) -> str:
    return "" if not r else f" ({_fmt(r[0])}–{_fmt(r[1])})"


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["# advgym beside the peer methods", ""]
    for row in rows:
        lines += [f"## {row['domain']} / {row['agent']} — p = {row['p']:.3g} ({row['pool_size']:,} pool entries, "
                  f"{row['failures']:,} failures; {row['trials']} trials per point)", ""]  # fmt: skip
        if "avf_data" in row:
            lines += [f"The AVF fitted on `{row['avf_data']}` ({row['avf_data_episodes']:,} episodes of the policy, "
                      "not counted below: add them to the AVF methods' figures); the methods that use no AVF are "
                      "those of the row without it.", ""]  # fmt: skip
        lines += ["| method | episodes to a first failure (95 % range) "
                  "| episodes to a 3-approximation at 95 % (range) |", "|---|---|---|"]  # fmt: skip
        for m in METHODS:
            if m not in row["estimation"] and "avf_data" in row:
                continue
            if m not in row["estimation"]:
                lines.append(f"| {m} | not run (the bounded run stopped first) | |")
                continue
            s, e = row["search"][m], row["estimation"][m]
            s_text = _fmt(s.get("mean")) + _rng(s.get("range95")) + (" exact" if s.get("exact") else "")
            if s.get("censored"):
                s_text = "≥ " + s_text + f" ({s['censored']} runs without a failure)"
            e_val = e.get("episodes_to_95")
            e_text = ("> grid" if e_val is None else _fmt(e_val)) + _rng(e.get("episodes_to_95_range"))
            e_text += " exact" if e.get("exact") else ""
            lines.append(f"| {m} | {s_text} | {e_text} |")
        search, estimation = winners(row)
        lines += ["", f"Fewest episodes to a first failure: **{search}**; to a 3-approximation at "
                  f"95 %: **{estimation}**.", ""]  # fmt: skip
    return "\n".join(lines) + "\n"


def winners(row: dict[str, Any]) -> tuple[str, str]:
    """The fewest episodes to a first failure and to a 3-approximation, among the methods the row has run."""
    done = [k for k in METHODS if k in row["estimation"]]
    return (_winner({k: row["search"][k].get("mean") for k in done}),
            _winner({k: row["estimation"][k].get("episodes_to_95") for k in done}))  # fmt: skip


def _winner(values: dict[str, float | None]) -> str:
    """The method with the fewest episodes; several, joined, when they tie."""
    finite = {k: v for k, v in values.items() if v is not None and np.isfinite(v)}
    if not finite:
        return "none"
    best = min(finite.values())
    tied = [k for k in finite if finite[k] == best]
    return tied[0] if len(tied) == 1 else ", ".join(tied) + " (tied)"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", action="append", choices=("synthetic", "cartpole", "highway", "idp"))
    parser.add_argument("--method", action="append", choices=METHODS,
                        help="only these (repeatable; default: all); the rest are kept from --out")  # fmt: skip
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--search-budget", type=int, default=20_000)
    parser.add_argument("--t-cap", type=int, default=60_000, help="largest budget the estimation walk tries")
    parser.add_argument("--synthetic-episodes", type=int, default=100_000)
    parser.add_argument("--avf-data", metavar="DIR",
                        help="fit the AVF on this dataset (e.g. a --harder-starts continuation) in place of the "
                             "agents' training data; default methods then vmc and those that use the AVF")  # fmt: skip
    parser.add_argument("--avf-data-label", default="other data", help="how the rows name --avf-data")
    parser.add_argument("--out", default=str(RESULTS / "peers"))
    parser.add_argument("--render", action="store_true", help="only write the .md again from --out's JSON")
    args = parser.parse_args(argv)
    out = Path(args.out)
    saved = json.loads(out.with_suffix(".json").read_text()) if out.with_suffix(".json").is_file() else {}
    rows: list[dict[str, Any]] = saved.get("rows", [])
    if args.render:
        atomic_write_bytes(out.with_suffix(".md"), lambda f: f.write(markdown(rows).encode()))
        return 0
    if not args.domain:
        parser.error("the following arguments are required: --domain (unless --render)")
    commands: list[str] = saved.get("commands", [])
    commands.append("python benchmarks/peers.py " + " ".join(sys.argv[1:] if argv is None else argv))
    avf_data = None if args.avf_data is None else FailureDataset.load(args.avf_data)
    default = AVF_METHODS if avf_data is not None else METHODS
    methods = [m for m in METHODS if (m in args.method if args.method else m in default)]
    for domain in args.domain:
        if domain == "synthetic":
            if avf_data is not None:
                parser.error("--avf-data: Synthetic-v0's AVF is its exact f*")
            targets = [synthetic_target(args.synthetic_episodes)]
        else:
            targets = pool_targets(domain, avf_data, args.avf_data_label)
        if not targets:
            print(f"[{domain}] no final agent's pool records robustness; skipped", flush=True)
        for target in targets:
            start = time.perf_counter()
            row = next((r for r in rows if (r["domain"], r["agent"]) == (domain, target.name)), None)
            if row is not None and (row.get("trials") != args.trials or row.get("pool_size") != target.n):
                if args.method:
                    raise SystemExit(f"{out.with_suffix('.json')}: {domain}/{target.name} was run with "
                                     f"{row.get('trials')} trials on {row.get('pool_size')} entries; rerun every "
                                     "method (no --method) or pass the same --trials")  # fmt: skip
                rows.remove(row)
                row = None
            if row is None:
                row = {"domain": domain, "agent": target.name, "p": target.p, "pool_size": target.n,
                       "failures": int(target.failure.sum()), "trials": args.trials,
                       "search": {}, "estimation": {}}  # fmt: skip
                if avf_data is not None:
                    row["avf_data"], row["avf_data_episodes"] = relative(Path(args.avf_data)), len(avf_data)
                rows.append(row)
            for m in methods:  # written after each method, so a bounded run keeps what it finished
                row["search"][m] = search_row(m, target, args.trials, args.search_budget)
                row["estimation"][m] = estimation_row(m, target, args.trials, args.t_cap)
                row.setdefault("seconds_by_method", {})[m] = time.perf_counter() - start
                start = time.perf_counter()
                atomic_write_json(out.with_suffix(".json"), {"commands": commands, "rows": rows})
                atomic_write_bytes(out.with_suffix(".md"), lambda f: f.write(markdown(rows).encode()))
            print(markdown([row]), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(refused_in_one_line(main))
