"""The peer methods against a known truth on Synthetic-v0: bias and interval coverage, live and on a finite P_X.

* live: the default scenario (p = 1.019e-3, exact by integration), episodes run by the engine in
  this process; the methods move in the latent space of P_X (:class:`~advgym.estimation.peers.space.LatentSpace`);
* finite: a pool of 4,000 real episodes of a wider disc (radius 0.05, width 0.01), P_X uniform over
  it, so p is its failure fraction exactly; the methods move in its
  :class:`~advgym.estimation.peers.space.FiniteSpace` (a k-nearest-neighbour kernel for splitting).

Run r uses seed r. Per method: the mean of p̂ / p with its standard error over the runs (unbiased:
1 within about 2 s.e.), the share of runs whose 95 % interval covers p (binomial s.e. in brackets),
and the mean episodes.

    nice -n 10 python benchmarks/peers_truth.py --runs 40
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from advgym.wrappers.synthetic import ConstantActionPolicy
from harness.agents import RESULTS

from advgym.data.dataset import atomic_write_bytes, atomic_write_json
from advgym.engine.envs import EnvSpec, get_initial_condition_wrapper
from advgym.engine.episode import episode_seeds
from advgym.engine.rollout import RolloutEngine, run_episodes
from advgym.estimation import CrossEntropyEstimator, FiniteSpace, LatentSpace, Seam, SplittingEstimator

METHODS: dict[str, Any] = {
    "cem (T = 1000)": (CrossEntropyEstimator(), {"episodes": 1000}),
    "ams (200 particles, 5 moves)": (SplittingEstimator(particles=200), {}),
    "ams (4 x 50 particles, 5 moves, t interval)": (SplittingEstimator(particles=50, replicas=4), {}),
}


def summarise(p: float, estimates: list[Any]) -> dict[str, Any]:
    ratio = np.array([e.p for e in estimates]) / p
    covered = np.array([e.ci_low <= p <= e.ci_high for e in estimates])
    n = len(estimates)
    return {"runs": n, "mean_p_hat_over_p": float(ratio.mean()), "se": float(ratio.std(ddof=1) / np.sqrt(n)),
            "coverage": float(covered.mean()), "coverage_se": float(np.sqrt(0.95 * 0.05 / n)),
            "mean_episodes": float(np.mean([e.episodes for e in estimates]))}  # fmt: skip


def finite_pool() -> tuple[FiniteSpace, Any, float]:
    env = EnvSpec("advgym/Synthetic-v0", {"radius": 0.05, "width": 0.01}).make()
    x = get_initial_condition_wrapper(env).sample_initial_conditions(4000, np.random.default_rng(0))
    outcomes = run_episodes(ConstantActionPolicy(0), env, x, episode_seeds(0, 4000), workers=1, progress=False)
    c = np.array([o.failure for o in outcomes])
    r = np.array([o.robustness for o in outcomes], dtype=np.float64)

    def evaluate(items: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        out = np.empty(len(items), dtype=[("failure", bool), ("robustness", np.float64)])
        out["failure"], out["robustness"] = c[items], r[items]
        return out

    return FiniteSpace(x), evaluate, float(c.mean())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=40)
    parser.add_argument("--out", default=str(RESULTS / "peers_truth"))
    args = parser.parse_args(argv)
    rows = []
    space, evaluate, p = finite_pool()
    for name, (method, kw) in METHODS.items():
        ests = [method.run(Seam(None, evaluate, space=space), seed=s, **kw).estimate for s in range(args.runs)]
        rows.append({"where": "finite (4,000 entries)", "p": p, "method": name, **summarise(p, ests)})
        print(rows[-1], flush=True)
    env = EnvSpec("advgym/Synthetic-v0").make()
    wrapper = get_initial_condition_wrapper(env)
    p_live = wrapper.true_failure_probability()
    with RolloutEngine(ConstantActionPolicy(0), env, workers=1, progress=False) as engine:
        for name, (method, kw) in METHODS.items():
            ests = [
                method.run(Seam(None, engine.run, space=LatentSpace(wrapper)), seed=s, **kw).estimate
                for s in range(args.runs)
            ]
            rows.append({"where": "live (latent space)", "p": p_live, "method": name, **summarise(p_live, ests)})
            print(rows[-1], flush=True)
    out = Path(args.out)
    atomic_write_json(out.with_suffix(".json"), {"runs": args.runs, "rows": rows})
    lines = ["| P_X | p | method | mean p̂/p ± s.e. | coverage of the 95 % interval (± s.e.) | mean episodes |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        mean = f"{r['mean_p_hat_over_p']:.3f} ± {r['se']:.3f}"
        cover = f"{100 * r['coverage']:.1f} % (± {100 * r['coverage_se']:.1f})"
        lines.append(f"| {r['where']} | {r['p']:.3g} | {r['method']} | {mean} | {cover} | {r['mean_episodes']:,.0f} |")
    text = f"Synthetic-v0, {args.runs} runs per row (run r: seed r).\n\n" + "\n".join(lines) + "\n"
    atomic_write_bytes(out.with_suffix(".md"), lambda f: f.write(text.encode()))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
