"""Throughput of the Ray backend against the local one, and the overhead Ray adds per episode.

For each domain the same episodes (x from P_X, seeds from ``episode_seeds``) are run by

* ``local w=1`` (in-process), ``local w=2`` (process pool) and
* ``ray w=1``, ``ray w=2`` (actors on a local Ray instance with 2 CPUs),

each with its pool already started (steady state; the start-up time, processes/actors, imports and
model loading, is reported separately as ``*_startup_s``). Every configuration must give the same
outcomes as ``local w=1``; the script checks it.

The overhead comes from ``advgym/Synthetic-v0``, a one-step episode with a constant policy (tens of
microseconds of work): Ray's time per episode there is almost all overhead, measured with one
episode per chunk (a round trip per episode) and with 8 per chunk (the engine's default for large
requests). ``driver_cpu_ms_per_chunk`` is the driver's CPU time per chunk (submitting, the
dispatcher thread, receiving; minus what Ray's threads in the driver use when idle, in the overhead
rows): the driver's share, which bounds how many workers one driver can feed.

The machine is shared, so the 1-minute load average is printed before and after: compare numbers
from one run. Ray starts workers 15 nice levels below the driver; this script runs them at the
driver's priority (``RAY_worker_niceness=0``) so the comparison with the local pool is fair.

    python benchmarks/bench_ray.py                     # CartPole (PPO 64x64), Highway, overhead
    python benchmarks/bench_ray.py --envs advgym/CartPole-v0 --episodes 200
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import advgym
from advgym.engine.envs import get_initial_condition_wrapper
from advgym.engine.episode import EpisodeOutcome, episode_seeds
from advgym.engine.ray_backend import init_ray
from advgym.engine.rollout import RolloutEngine

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness.bench_models import format_row, make_model

DEFAULT_EPISODES = {"advgym/CartPole-v0": 200, "advgym/Highway-v0": 24}
TRAIN_STEPS = {"advgym/CartPole-v0": 2048, "advgym/Highway-v0": 0}  # untrained PPO drives (and crashes) too
CONFIGS = [("local", 1), ("local", 2), ("ray", 1), ("ray", 2)]


def constant_action(obs: np.ndarray) -> int:
    return 0


def timed_run(
    policy: object, env_id: str, xs: np.ndarray, seeds: np.ndarray, backend: str, workers: int, chunk_size: int | None
) -> tuple[list[EpisodeOutcome], float, float, float, int]:
    """(outcomes, start-up s, run s, driver CPU s, chunks) for one configuration, pool warmed up first."""
    start = time.perf_counter()
    with RolloutEngine(policy, env_id, workers=workers, progress=False, backend=backend, chunk_size=chunk_size) as eng:
        warm = 2 * workers
        list(eng.run(xs[:warm], seeds[:warm]))  # start the workers (each gets a chunk), load the model
        startup_s = time.perf_counter() - start
        start, cpu_start = time.perf_counter(), time.process_time()
        outcomes = list(eng.run(xs, seeds))
        run_s, cpu_s = time.perf_counter() - start, time.process_time() - cpu_start
        size = eng._chunk_size(len(xs))
    return outcomes, startup_s, run_s, cpu_s, -(-len(xs) // size)


def bench_env(env_id: str, episodes: int, directory: Path) -> dict:
    path = make_model(env_id, directory, TRAIN_STEPS)
    env = gym.make(env_id)
    xs = get_initial_condition_wrapper(env).sample_initial_conditions(episodes, np.random.default_rng(0))
    seeds = episode_seeds(0, episodes)
    row: dict = {"env": env_id, "episodes": episodes}
    reference = None
    for backend, workers in CONFIGS:
        outcomes, startup_s, run_s, cpu_s, chunks = timed_run(path, env_id, xs, seeds, backend, workers, None)
        if reference is None:
            reference = outcomes
            row["mean_length"] = sum(o.length for o in outcomes) / episodes
            row["failures"] = sum(o.failure for o in outcomes)
        assert outcomes == reference, f"{env_id}: {backend} with {workers} workers disagrees with local w=1"
        key = f"{backend}_w{workers}"
        row[f"{key}_eps_per_s"] = episodes / run_s
        row[f"{key}_startup_s"] = startup_s
        if backend == "ray":
            row[f"{key}_driver_cpu_ms_per_chunk"] = 1e3 * cpu_s / chunks
    return row


def bench_overhead(episodes: int) -> dict:
    """Ray's cost per episode and per chunk, from one-step episodes that cost almost nothing to run."""
    env_id = "advgym/Synthetic-v0"
    env = gym.make(env_id)
    xs = get_initial_condition_wrapper(env).sample_initial_conditions(episodes, np.random.default_rng(0))
    seeds = episode_seeds(0, episodes)
    reference, _, local_s, _, _ = timed_run(constant_action, env_id, xs, seeds, "local", 1, 1)
    row: dict = {"env": env_id, "episodes": episodes, "local_w1_ms_per_ep": 1e3 * local_s / episodes}
    idle = idle_driver_cpu_per_s()
    row["idle_driver_cpu_ms_per_s"] = 1e3 * idle
    for workers, chunk in ((1, 1), (1, 8), (2, 1), (2, 8)):
        outcomes, _, run_s, cpu_s, chunks = timed_run(constant_action, env_id, xs, seeds, "ray", workers, chunk)
        assert outcomes == reference, f"overhead run (w={workers}, chunk={chunk}) disagrees with local w=1"
        key = f"ray_w{workers}_chunk{chunk}"
        row[f"{key}_overhead_ms_per_ep"] = 1e3 * (run_s - local_s) / episodes
        row[f"{key}_driver_cpu_ms_per_chunk"] = 1e3 * (cpu_s - idle * run_s) / chunks
    return row


def idle_driver_cpu_per_s(seconds: float = 10.0) -> float:
    """CPU s per wall s the connected driver spends doing nothing (Ray's own threads), to subtract."""
    start, cpu_start = time.perf_counter(), time.process_time()
    time.sleep(seconds)
    return (time.process_time() - cpu_start) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--envs", nargs="*", default=None, help="env ids (default: CartPole, Highway; none: overhead only)"
    )
    parser.add_argument("--episodes", type=int, default=None, help="episodes per env (default: per-env)")
    parser.add_argument("--overhead-episodes", type=int, default=400, help="one-step episodes for the overhead")
    parser.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)  # as in every worker: a fair single-core in-process baseline
    env_ids = [e for e in DEFAULT_EPISODES if e in gym.registry] if args.envs is None else args.envs
    print(f"advgym {advgym.__version__}; cpu_count {os.cpu_count()}; load average before {os.getloadavg()}")
    start = time.perf_counter()
    os.environ.setdefault("RAY_worker_niceness", "0")  # before Ray starts (see the docstring)
    cpus = init_ray(workers=2)
    print(f"Ray ({cpus} CPUs) ready in {time.perf_counter() - start:.1f} s", flush=True)
    rows = [bench_overhead(args.overhead_episodes)]
    print(format_row(rows[-1]), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for env_id in env_ids:
            rows.append(bench_env(env_id, args.episodes or DEFAULT_EPISODES.get(env_id, 100), Path(tmp)))
            print(format_row(rows[-1]), flush=True)
    print(f"load average after {os.getloadavg()}")
    print("eps_per_s: wall-clock episodes/s, pool started; overhead: Ray's extra wall-clock time per episode")
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
