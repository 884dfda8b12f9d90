"""Throughput of the rollout engine against a plain Python loop, with 1 and 2 workers.

For each domain, the same episodes (x drawn from P_X, seeds from ``episode_seeds``) are run

* ``raw``: a plain loop ``env.reset(seed, options={"initial_condition": x})`` / ``model.predict`` /
  ``env.step`` in this process — the floor the engine is measured against;
* ``engine w=1``: ``RolloutEngine(workers=1)`` (in-process);
* ``engine w=N``: ``RolloutEngine(workers=N)`` with the pool already started (steady state); the
  pool start-up time (processes, imports, model loading) is reported separately.

Every configuration must give the same outcomes as the raw loop; the script checks it. The machine
is shared, so the 1-minute load average is printed before and after: compare numbers from one run.

    python benchmarks/bench_rollout.py                       # CartPole (PPO 64x64), Highway if present
    python benchmarks/bench_rollout.py --envs advgym/Highway-v0 --episodes 40

``--alternate R`` measures steps/s instead, in alternation inside this process so that a loaded
machine slows every configuration alike: R rounds, each running the same episodes as ``fixed``
(the raw simulator with a fixed action, no policy), ``raw`` (the raw loop with the policy), and the
engine with 1 and with 2 workers (pools started once, before the first round); per configuration
the median steps/s over the rounds and its range, and per round the ratio engine / raw (median and
range). Written to ``--out`` (default ``benchmarks/results/rollout_throughput.{json,md}``).

    python benchmarks/bench_rollout.py --alternate 5          # CartPole, Highway, HumanoidStand
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from harness.bench_models import fixed_action_loop, format_row, make_model
from stable_baselines3 import PPO

import advgym
from advgym.engine.envs import get_initial_condition_wrapper
from advgym.engine.episode import episode_seeds
from advgym.engine.rollout import RolloutEngine

DEFAULT_EPISODES = {"advgym/CartPole-v0": 200, "advgym/Highway-v0": 60}
ALTERNATE_EPISODES = {"advgym/CartPole-v0": 40, "advgym/Highway-v0": 12, "advgym/HumanoidStand-v0": 40}


def raw_loop(model: PPO, env: gym.Env, xs: np.ndarray, seeds: np.ndarray) -> list[tuple[bool, float, int]]:
    results = []
    for x, seed in zip(xs, seeds, strict=True):
        obs, _ = env.reset(seed=int(seed), options={"initial_condition": x})
        done, failure, ret, length = False, False, 0.0, 0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            ret, length = ret + float(reward), length + 1
            failure = failure or bool(info["failure"])
            done = terminated or truncated
        results.append((failure, ret, length))
    return results


def worker_cpu_seconds(pids: list[int]) -> float:
    """User + system CPU time of the given processes (Linux /proc), so overhead can be told apart from load."""
    total = 0
    for pid in pids:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14 and 15 of stat)
    return total / os.sysconf("SC_CLK_TCK")


def bench_env(env_id: str, episodes: int, worker_counts: list[int], directory: Path) -> dict:
    import torch

    torch.set_num_threads(1)  # as in the engine's workers; a fair single-core baseline
    path = make_model(env_id, directory)
    model = PPO.load(path, device="cpu")
    env = gym.make(env_id)
    xs = get_initial_condition_wrapper(env).sample_initial_conditions(episodes, np.random.default_rng(0))
    seeds = episode_seeds(0, episodes)

    raw_loop(model, env, xs[:2], seeds[:2])  # warm-up
    start, cpu_start = time.perf_counter(), time.process_time()
    reference = raw_loop(model, env, xs, seeds)
    raw_s, raw_cpu = time.perf_counter() - start, time.process_time() - cpu_start
    steps = sum(length for _, _, length in reference)
    row: dict = {
        "env": env_id,
        "episodes": episodes,
        "mean_length": steps / episodes,
        "failures": sum(f for f, _, _ in reference),
        "raw_eps_per_s": episodes / raw_s,
        "raw_cpu_ms_per_ep": 1e3 * raw_cpu / episodes,
    }
    for workers in worker_counts:
        start = time.perf_counter()
        with RolloutEngine(path, env_id, workers=workers, progress=False) as engine:
            list(engine.run(xs[: max(workers, 1) * 2], seeds[: max(workers, 1) * 2]))  # start the pool, warm up
            startup_s = time.perf_counter() - start
            pids = engine.backend.worker_pids() if hasattr(engine.backend, "worker_pids") else []
            start, cpu_start, workers_cpu = time.perf_counter(), time.process_time(), worker_cpu_seconds(pids)
            outcomes = list(engine.run(xs, seeds))
            run_s = time.perf_counter() - start
            cpu = time.process_time() - cpu_start + worker_cpu_seconds(pids) - workers_cpu
        got = [(o.failure, o.episode_return, o.length) for o in outcomes]
        assert got == reference, f"{env_id}: engine with {workers} workers disagrees with the raw loop"
        row[f"w{workers}_eps_per_s"] = episodes / run_s
        row[f"w{workers}_cpu_ms_per_ep"] = 1e3 * cpu / episodes  # main process + workers
        row[f"w{workers}_startup_s"] = startup_s
    return row


def alternate_env(env_id: str, episodes: int, rounds: int, directory: Path) -> dict:
    """Steps/s of the fixed-action simulator, the raw policy loop and the engine (1 and 2 workers), interleaved."""
    import torch

    torch.set_num_threads(1)
    path = make_model(env_id, directory)
    model = PPO.load(path, device="cpu")
    env = gym.make(env_id)
    xs = get_initial_condition_wrapper(env).sample_initial_conditions(episodes, np.random.default_rng(0))
    seeds = episode_seeds(0, episodes)
    reference = raw_loop(model, env, xs, seeds)
    lengths = [length for _, _, length in reference]
    steps = sum(lengths)
    rates: dict[str, list[float]] = {"fixed": [], "raw": [], "engine_w1": [], "engine_w2": []}
    match = {"engine_w1": True, "engine_w2": True}
    with RolloutEngine(path, env_id, workers=1, progress=False) as e1, RolloutEngine(path, env_id, workers=2,
                                                                                    progress=False) as e2:  # fmt: skip
        for engine in (e1, e2):
            list(engine.run(xs[:2], seeds[:2]))  # start the pools, warm up
        for _ in range(rounds):
            start = time.perf_counter()
            fixed_steps = fixed_action_loop(env, xs, seeds, lengths)
            rates["fixed"].append(fixed_steps / (time.perf_counter() - start))
            start = time.perf_counter()
            raw_loop(model, env, xs, seeds)
            rates["raw"].append(steps / (time.perf_counter() - start))
            for name, engine in (("engine_w1", e1), ("engine_w2", e2)):
                start = time.perf_counter()
                got = [(o.failure, o.episode_return, o.length) for o in engine.run(xs, seeds)]
                rates[name].append(steps / (time.perf_counter() - start))
                match[name] = match[name] and got == reference
    row: dict = {"env": env_id, "episodes": episodes, "steps": steps, "mean_length": steps / episodes,
                 "rounds": rounds, "outcomes_match_raw": match}  # fmt: skip
    for name, values in rates.items():
        row[f"{name}_steps_per_s"] = [float(v) for v in values]
    raw = np.array(rates["raw"])
    for name in ("fixed", "engine_w1", "engine_w2"):
        ratio = np.array(rates[name]) / raw
        row[f"{name}_over_raw"] = {"median": float(np.median(ratio)), "min": float(ratio.min()),
                                   "max": float(ratio.max())}  # fmt: skip
    return row


def alternate_markdown(rows: list[dict], load: tuple[tuple[float, ...], tuple[float, ...]]) -> str:
    def rng(values: list[float]) -> str:
        return f"{np.median(values):.0f} [{min(values):.0f}, {max(values):.0f}]"

    def ratio(r: dict) -> str:
        return f"{r['median']:.2f} [{r['min']:.2f}, {r['max']:.2f}]"

    lines = [
        f"## Rollout throughput, steps/s (under load: 2 cores shared with other jobs; {rows[0]['rounds']} rounds)", "",
        "Median steps/s over the rounds [range]; the configurations run in alternation, each round the same episodes "
        "(the policy's), so load slows them alike; ratios are per round, to the raw policy loop in that round "
        "(median [range]). `fixed`: the simulator stepping one fixed action for as many steps (no policy); `raw`: "
        "a plain reset / predict / step loop; engine: `RolloutEngine` with 1 worker (in-process) and 2 worker "
        f"processes. Load average (1, 5, 15 min) before {load[0]}, after {load[1]}.", "",
        "| env | episodes | steps | fixed | raw (sim + policy) | engine, 1 worker | engine, 2 workers "
        "| fixed / raw | engine w1 / raw | engine w2 / raw | outcomes = raw |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in rows:
        same = ", ".join(f"{k[-2:]} {'yes' if v else 'no'}" for k, v in r["outcomes_match_raw"].items())
        lines.append(
            f"| {r['env']} | {r['episodes']} | {r['steps']} | {rng(r['fixed_steps_per_s'])} | "
            f"{rng(r['raw_steps_per_s'])} | {rng(r['engine_w1_steps_per_s'])} | {rng(r['engine_w2_steps_per_s'])} | "
            f"{ratio(r['fixed_over_raw'])} | {ratio(r['engine_w1_over_raw'])} | {ratio(r['engine_w2_over_raw'])} | "
            f"{same} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=None, help="env ids (default: CartPole, and Highway if present)")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per env (default: per-env)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    parser.add_argument("--alternate", type=int, default=0, metavar="R", help="steps/s in R interleaved rounds")
    args = parser.parse_args()
    if args.alternate:
        load_before = os.getloadavg()
        with tempfile.TemporaryDirectory() as tmp:
            rows = []
            for env_id in args.envs or list(ALTERNATE_EPISODES):
                rows.append(alternate_env(env_id, args.episodes or ALTERNATE_EPISODES.get(env_id, 20), args.alternate,
                                          Path(tmp)))  # fmt: skip
                print(format_row({k: v for k, v in rows[-1].items() if not isinstance(v, (list, dict))}), flush=True)
        out = args.out or Path(__file__).resolve().parent / "results" / "rollout_throughput.json"
        out.write_text(json.dumps({"load_before": load_before, "load_after": os.getloadavg(), "rows": rows}, indent=2))
        text = alternate_markdown(rows, (load_before, os.getloadavg()))
        out.with_suffix(".md").write_text(text)
        print(text)
        return
    env_ids = args.envs or [e for e in DEFAULT_EPISODES if e in gym.registry]
    print(f"advgym {advgym.__version__}; cpu_count {os.cpu_count()}; load average before {os.getloadavg()}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for env_id in env_ids:
            row = bench_env(env_id, args.episodes or DEFAULT_EPISODES.get(env_id, 100), args.workers, Path(tmp))
            rows.append(row)
            print(format_row(row), flush=True)
    print(f"load average after {os.getloadavg()}")
    print("eps_per_s: wall-clock episodes/s; cpu_ms_per_ep: CPU time per episode over all our processes")
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
