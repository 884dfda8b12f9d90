"""Benchmark AVF fitting: fit time, held-out AUC and log-loss, and prediction throughput per architecture.

Usage:
    python benchmarks/bench_avf.py                                   # a synthetic 10⁵-episode run
    python benchmarks/bench_avf.py examples/agents/cartpole/dataset  # recorded FailureDatasets
    python benchmarks/bench_avf.py --archs mlp --max-steps 2000 --candidates 100000 DATASET...

The synthetic run mimics a training run (the continuation setting of Uesato et al., 2019,
Section 3.3): x uniform on [-1, 1]⁴, four failure modes at (±½, ±½) in (x0, x1), a failure
threshold rising with training progress, ≈ 20 % failures over the run and ≈ 0.1 % at the final
agent. Throughput is the number of candidate initial conditions scored per second at the final
agent (what the AVF adversary and estimator do), on one CPU thread unless ``--threads`` says more.
Times are given as wall clock and as this process's CPU time: on a shared machine the CPU time is
what the same run takes on an idle core.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np
import torch

from advgym.avf.model import AVF
from advgym.avf.trainer import AVFTrainer, roc_auc
from advgym.data.dataset import FailureDataset


@dataclass
class Args:
    datasets: list[str]
    """FailureDataset directories (none: the synthetic run)."""
    archs: list[str]
    """architectures to fit."""
    episodes: int
    """episodes in the synthetic run."""
    max_steps: int | None
    """step budget per fit (default: the trainer's)."""
    candidates: int
    """candidates scored in the throughput measurement."""
    threads: int
    """torch threads for fitting and prediction."""
    seed: int
    """seed of the synthetic data, the fits and the candidates."""


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("datasets", nargs="*", help="FailureDataset directories (default: a synthetic run)")
    parser.add_argument("--archs", nargs="+", default=["mlp", "dnd"], choices=["mlp", "dnd"])
    parser.add_argument("--episodes", type=int, default=100_000, help="episodes in the synthetic run")
    parser.add_argument("--max-steps", type=int, default=None, help="step budget per fit (default: the trainer's)")
    parser.add_argument("--candidates", type=int, default=20_000, help="candidates scored for the throughput")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--seed", type=int, default=0)
    return Args(**vars(parser.parse_args()))


def f_star(x: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """The synthetic run's true failure probability (the same f* as tests/test_avf.py)."""
    r = 0.5 + 0.55 * theta[:, 0] - 0.3 * theta[:, 1]
    return 1.0 / (1.0 + np.exp(-50.0 * (np.abs(np.sin(np.pi * x[:, 0]) * np.sin(np.pi * x[:, 1])) - r)))


def synthetic_run(n: int, seed: int) -> FailureDataset:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, (n, 4))
    progress = rng.uniform(0.0, 1.0, n)
    theta = np.stack([progress, 0.5 * (1.0 - progress) * rng.uniform(0.0, 1.0, n)], axis=1)
    meta = {"env_id": "synthetic", "initial_condition_names": ["x0", "x1", "x2", "x3"]}
    return FailureDataset(x=x, theta=theta, failure=rng.uniform(size=n) < f_star(x, theta), meta=meta)


def final_agent_auc(avf: AVF, seed: int) -> float | None:
    """AUC on 2·10⁵ fresh episodes of the synthetic run's final agent."""
    rng = np.random.default_rng(seed + 1)
    x = rng.uniform(-1.0, 1.0, (200_000, 4))
    failure = rng.uniform(size=len(x)) < f_star(x, np.tile([1.0, 0.0], (len(x), 1)))
    return roc_auc(failure, avf.predict(x))


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    sources = [(path, FailureDataset.load(path)) for path in args.datasets]
    if not sources:
        sources = [(f"synthetic ({args.episodes:,} episodes)", synthetic_run(args.episodes, args.seed))]
    header = f"{'dataset':<34} {'arch':<4} {'N':>8} {'fail %':>7} {'fit s':>7} {'fit cpu':>7} {'steps':>6} {'AUC':>6} {'logloss':>8} {'base':>8} {'final AUC':>9} {'pred/s':>9} {'pred/cpu-s':>10}"  # noqa: E501
    rows = []
    for name, dataset in sources:
        for arch in args.archs:
            start, cpu = time.perf_counter(), time.process_time()
            avf = AVFTrainer(arch, seed=args.seed, max_steps=args.max_steps, num_threads=args.threads).fit(dataset)
            fit_s, fit_cpu = time.perf_counter() - start, time.process_time() - cpu
            candidates = dataset.x[np.random.default_rng(args.seed).integers(len(dataset), size=args.candidates)]
            avf.predict(candidates[:10])  # warm-up (a DND embeds its memory here)
            start, cpu = time.perf_counter(), time.process_time()
            avf.predict(candidates)
            throughput = args.candidates / (time.perf_counter() - start)
            throughput_cpu = args.candidates / (time.process_time() - cpu)
            r = avf.fit_report
            assert r is not None
            final_auc = final_agent_auc(avf, args.seed) if name.startswith("synthetic") else None
            rows.append(
                f"{name[-34:]:<34} {arch:<4} {len(dataset):>8,} {100 * dataset.failure.mean():>7.3f} "
                f"{fit_s:>7.1f} {fit_cpu:>7.1f} "
                f"{r.steps:>6} {_fmt(r.held_out_auc):>6} {r.held_out_log_loss:>8.4f} {r.base_rate_log_loss:>8.4f} "
                f"{_fmt(final_auc):>9} {throughput:>9,.0f} {throughput_cpu:>10,.0f}"
            )
            print(rows[-1], flush=True)
    print()
    print(header)
    print("\n".join(rows))


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


if __name__ == "__main__":
    main()
