"""Does an AVF rank the failures of the committed InvertedDoublePendulum PPO? AUC on its own 10,000 P_X episodes.

The test set is the policy's 10,000 noise-free episodes of plain Monte Carlo on the stock env
(``benchmarks/results/stock_envs_idp-ppo_mc.jsonl``, 21 failures): each x is the reset noise the
stock env's ``reset(seed)`` adds to ``init_qpos``/``init_qvel``, read back without running the episode
(``advgym/StockLocomotion-v0`` runs the same episode from that x). Each AVF is fitted as
``advgym-evaluate`` fits one (``AVFTrainer("mlp", seed=0)``) on one source of data, and asked about those
x at the agent under test's θ = (progress 1, noise 0):

* ``training``: the run's recorded training episodes (``examples/agents/idp_ppo_s0/dataset``);
* ``continuation, noise only``: the final policy under exploration noise 0, 0.1, 0.2, 0.3, 0.5 on P_X (what
  ``advgym-evaluate`` makes without ``--harder-starts``; ``harder_starts=False``);
* ``continuation, small noise only``: the same at noise 0, 0.01, 0.02, 0.03, 0.05;
* ``continuation with harder starts``: what ``advgym-evaluate --harder-starts`` makes: those five noise levels,
  and the policy without noise from the stock env's reset noise at 1.5× and 2× its scale.

Each continuation is 1,000 episodes, seed 0, made once and resumably in ``runs/idp_avf/<name>``. The AUC's
standard error is Hanley & McNeil's (1982) with 21 failures.

    python benchmarks/idp_avf.py data     # the three continuation datasets (≈ 10 min on one loaded core)
    python benchmarks/idp_avf.py fit      # results/idp_avf.json and results/idp_avf.md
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
ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
POLICY = ROOT / "examples" / "agents" / "idp_ppo_s0" / "model.zip"
TRAINING = ROOT / "examples" / "agents" / "idp_ppo_s0" / "dataset"
MC = RESULTS / "stock_envs_idp-ppo_mc.jsonl"
ENV_ID = "InvertedDoublePendulum-v5"
EPISODES = 1000
CONTINUATIONS = {  # name: (noise levels, harder starts)
    "continuation, noise only": ("noise-only", (0.0, 0.1, 0.2, 0.3, 0.5), False),
    "continuation, small noise only": ("small-noise", (0.0, 0.01, 0.02, 0.03, 0.05), False),
    "continuation with harder starts": ("default", (0.0, 0.1, 0.2, 0.3, 0.5), True),
}


def monte_carlo_x() -> tuple[np.ndarray, np.ndarray]:
    """(x, failure) of the stock-env Monte Carlo episodes: x read back from each episode's ``reset(seed)``."""
    import gymnasium as gym

    stock: Any = gym.make(ENV_ID).unwrapped
    xs, failures = [], []
    for line in MC.read_text().splitlines():
        episode = json.loads(line)
        stock.reset(seed=int(episode["seed"]))
        data = stock.data
        xs.append(np.concatenate([data.qpos - stock.init_qpos, data.qvel - stock.init_qvel]))
        failures.append(bool(episode["failure"]))
    return np.array(xs), np.array(failures)


def make_data(workers: int) -> None:
    """Each continuation dataset of the committed policy on the stock env (resumable through its episode log)."""
    from advgym.data.continuation import continuation_dataset
    from advgym.engine.envs import EnvSpec

    for name, (folder, levels, harder) in CONTINUATIONS.items():
        start = time.time()
        data = continuation_dataset(POLICY, EnvSpec(env_id=ENV_ID), ROOT / "runs" / "idp_avf" / folder,
                                    episodes=EPISODES, noise_levels=levels, seed=0, workers=workers,
                                    progress=False, harder_starts=harder)  # fmt: skip
        harder_members = int(data.env_index.max()) + 1 - len(levels)
        members = [f"noise {v:g}" for v in levels] + [f"harder start {h}" for h in range(harder_members)]
        by_member = {m: [int(data.failure[data.env_index == i].sum()), int((data.env_index == i).sum())]
                     for i, m in enumerate(members)}  # fmt: skip
        print(f"{name}: {len(data)} episodes, {int(data.failure.sum())} failures, by member {by_member} "
              f"({time.time() - start:.0f} s)", flush=True)  # fmt: skip


def proposal_gain(f: np.ndarray, failure: np.ndarray) -> tuple[float, float]:
    """What the AVF estimator's proposal would do on the Monte Carlo episodes, taken as P_X (uniform over them).

    The proposal q ∝ h · P_X with ``AVFEstimator``'s defaults (α = ½, floor 0.1) fixed from f on those x;
    returns (the failures' share of q, the relative variance of one importance-weighted episode,
    E_q[(C w)²] / p² − 1 with w = Z / h: plain Monte Carlo's is 1/p − 1).
    """
    from advgym.estimation import AVFEstimator

    h = AVFEstimator(None).proposal(f)(f)
    z, p = float(h.mean()), float(failure.mean())
    share = float(h[failure].sum() / h.sum())
    return share, float(np.mean(failure * z / h) / p**2 - 1)


def fit() -> dict[str, Any]:
    """AUC (on the Monte Carlo episodes) of the AVF fitted on each data source."""
    from stock_avf import auc_standard_error

    from advgym.avf.trainer import AVFTrainer, roc_auc
    from advgym.data.dataset import FailureDataset
    from advgym.data.theta import final_theta

    x, failure = monte_carlo_x()
    sources = {"training": FailureDataset.load(TRAINING)}
    for name, (folder, _, _) in CONTINUATIONS.items():
        sources[name] = FailureDataset.load(ROOT / "runs" / "idp_avf" / folder / "continuation")
    n1 = int(failure.sum())
    record: dict[str, Any] = {"policy": str(POLICY.relative_to(ROOT)), "test_episodes": len(x), "test_failures": n1,
                              "rows": []}  # fmt: skip
    for name, data in sources.items():
        avf = AVFTrainer("mlp", seed=0, progress=False).fit(data)
        report = avf.fit_report
        predicted = avf.predict(x, np.tile(final_theta(data.theta_names), (len(x), 1)))
        auc = roc_auc(failure, predicted)
        assert auc is not None
        share, variance = proposal_gain(predicted, failure)
        at_final = (data.theta[:, 0] == 1.0) & (data.theta[:, 1] == 0.0)
        row = {"data": name, "episodes": len(data), "failures": int(data.failure.sum()),
               "noise_free_final_agent": [int(data.failure[at_final].sum()), int(at_final.sum())],
               "auc_on_mc": auc, "auc_on_mc_se": auc_standard_error(auc, n1, len(x) - n1),
               "mean_predicted_on_mc": float(predicted.mean()), "failure_share_under_q": share,
               "is_relative_variance": variance, "mc_relative_variance": float(1 / failure.mean() - 1),
               "own_held_out_auc": None if report is None else report.held_out_auc}  # fmt: skip
        record["rows"].append(row)
        print(json.dumps(row), flush=True)
    (RESULTS / "idp_avf.json").write_text(json.dumps(record, indent=2) + "\n")
    lines = [f"AVF (`mlp`, split seed 0) fitted on each source, asked about the {len(x):,} Monte Carlo episodes of "
             f"`{record['policy']}` on the stock env ({n1} failures, p = {n1 / len(x):.2g}) at θ = (1, 0):", "",
             "| data | episodes | failures | of them: the agent under test, noise-free (failures / episodes) "
             "| AUC on the Monte Carlo episodes (± 1 s.e.) | mean f there | AUC on its own held-out part "
             f"| failures' share of the AVF estimator's q there (P_X: {n1 / len(x):.2g}) "
             f"| relative variance per episode (plain MC: {len(x) / n1 - 1:.0f}) |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in record["rows"]:
        f0, n0 = r["noise_free_final_agent"]
        own = "—" if r["own_held_out_auc"] is None else f"{r['own_held_out_auc']:.3f}"
        lines.append(f"| {r['data']} | {r['episodes']:,} | {r['failures']:,} | {f0} / {n0} | {r['auc_on_mc']:.3f} ± "
                     f"{r['auc_on_mc_se']:.3f} | {r['mean_predicted_on_mc']:.2g} | {own} | "
                     f"{r['failure_share_under_q']:.2g} | {r['is_relative_variance']:.0f} |")  # fmt: skip
    (RESULTS / "idp_avf.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("data", "fit"))
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    if args.what == "data":
        make_data(args.workers)
    else:
        fit()


if __name__ == "__main__":
    main()
