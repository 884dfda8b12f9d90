"""What the advgym wrappers cost, and how often naive policies fail under each domain's P_X.

For every domain this prints
  * steps/s of the wrapped env against the raw simulator with the same settings (random actions,
    resets included), as CPU time of this process (robust to other load on the machine) and wall time;
    rounds alternate raw and wrapped so that drifting load hits both alike;
  * CPU (and wall) seconds per episode of the wrapped env under each policy;
  * the failure rate under P_X of a uniformly random policy and of a constant one (CartPole: push
    left; Highway: IDLE; Humanoid: zero torques), with the episode counts and a 95 % Wilson interval.
    The rate is also broken down by P_X component (``sample_components``: Highway's scene
    generators, CartPole's and the humanoid's nominal and hard starts).

    python benchmarks/bench_wrappers.py                # all domains, default counts
    python benchmarks/bench_wrappers.py --domains highway --episodes 0.5
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from advgym.wrappers.base import InitialConditionWrapper
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.wrappers import TimeLimit

import advgym  # noqa: F401  (registers the advgym/* ids)


@dataclass
class Domain:
    env_id: str
    make_wrapped: Callable[[], InitialConditionWrapper]
    make_raw: Callable[[], gym.Env]
    constant_action: Callable[[gym.Space], Any]
    constant_name: str
    throughput_steps: int
    episodes: int


def _cartpole() -> Domain:
    from advgym.wrappers.cartpole import CartPoleScenario

    return Domain(
        "advgym/CartPole-v0",
        lambda: CartPoleScenario(),
        lambda: TimeLimit(CartPoleEnv(), max_episode_steps=200),
        lambda space: 0,
        "push left",
        20_000,
        300,
    )


def _highway() -> Domain:
    from advgym.wrappers.highway import HighwayScenario
    from highway_env.envs.highway_env import HighwayEnvFast

    def raw() -> gym.Env:
        # highway-fast with the same road, vehicle count, duration and observation (highway-env's own
        # pandas Kinematics code, which the wrapper replaces by FastKinematicObservation), and its own
        # random scenes.
        observation = {"type": "Kinematics", "vehicles_count": 7, "see_behind": True}
        return HighwayEnvFast(
            config={"lanes_count": 3, "vehicles_count": 6, "duration": 20, "observation": observation}
        )

    return Domain("advgym/Highway-v0", lambda: HighwayScenario(), raw, lambda space: 1, "IDLE", 400, 100)


def _humanoid() -> Domain:
    from advgym.wrappers.humanoid import HumanoidStandScenario

    def raw() -> gym.Env:
        return gym.make(
            "Humanoid-v5",
            forward_reward_weight=0.0,
            include_cinert_in_observation=False,
            include_cvel_in_observation=False,
            include_qfrc_actuator_in_observation=False,
            include_cfrc_ext_in_observation=False,
            max_episode_steps=300,
            disable_env_checker=True,
        )

    return Domain(
        "advgym/HumanoidStand-v0",
        lambda: HumanoidStandScenario(),
        raw,
        lambda space: np.zeros(space.shape, dtype=space.dtype),
        "zero torques",
        5_000,
        300,
    )


DOMAINS = {"cartpole": _cartpole, "highway": _highway, "humanoid": _humanoid}


def throughput(env: gym.Env, steps: int, seed: int) -> tuple[float, float, int]:
    """CPU and wall seconds for ``steps`` random-action steps, resetting when an episode ends."""
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    env.reset(seed=seed)
    episodes = 0
    cpu, wall = time.process_time(), time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
            episodes += 1
    return time.process_time() - cpu, time.perf_counter() - wall, episodes


def failure_rate(
    env: InitialConditionWrapper, policy: Callable[[], Any], xs: np.ndarray, seed: int
) -> tuple[np.ndarray, float, float]:
    """Failure flag of one episode per x (episode seeds seed, seed+1, ...), CPU and wall seconds taken."""
    failures = np.zeros(len(xs), dtype=bool)
    cpu, wall = time.process_time(), time.perf_counter()
    for i, x in enumerate(xs):
        env.reset(seed=seed + i, options={"initial_condition": x})
        while True:
            _, _, terminated, truncated, info = env.step(policy())
            if terminated or truncated:
                failures[i] = info["failure"]
                break
    return failures, time.process_time() - cpu, time.perf_counter() - wall


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def rate(failures: np.ndarray) -> str:
    k, n = int(failures.sum()), len(failures)
    low, high = wilson(k, n)
    return f"{k}/{n} = {k / n:.3f} [{low:.3f}, {high:.3f}]"


def bench(domain: Domain, rounds: int, episode_scale: float, seed: int) -> None:
    wrapped, raw = domain.make_wrapped(), domain.make_raw()
    print(f"\n== {domain.env_id}  config {wrapped.config()}")
    cpu_rates: dict[str, list[float]] = {"raw": [], "wrapped": []}
    wall_rates: dict[str, list[float]] = {"raw": [], "wrapped": []}
    for r in range(rounds):
        for name, env in (("raw", raw), ("wrapped", wrapped)):
            cpu, wall, _ = throughput(env, domain.throughput_steps, seed + r)
            cpu_rates[name].append(domain.throughput_steps / cpu)
            wall_rates[name].append(domain.throughput_steps / wall)
    raw_cpu, wrapped_cpu = statistics.median(cpu_rates["raw"]), statistics.median(cpu_rates["wrapped"])
    print(
        f"steps/s (median of {rounds} rounds of {domain.throughput_steps} random-action steps): "
        f"raw {raw_cpu:.0f}, wrapped {wrapped_cpu:.0f} per CPU second "
        f"(overhead {100 * (raw_cpu / wrapped_cpu - 1):+.1f} %); wall clock raw "
        f"{statistics.median(wall_rates['raw']):.0f}, wrapped {statistics.median(wall_rates['wrapped']):.0f}"
    )

    n = max(1, round(domain.episodes * episode_scale))
    rng = np.random.default_rng(seed)
    xs, kinds = wrapped.sample_components(n, rng)
    wrapped.action_space.seed(seed)
    policies = {
        "random": wrapped.action_space.sample,
        domain.constant_name: lambda: domain.constant_action(wrapped.action_space),
    }
    for name, policy in policies.items():
        failures, cpu, wall = failure_rate(wrapped, policy, xs, seed)
        print(
            f"{name:>13} policy: failure rate {rate(failures)}; {cpu / n:.4f} CPU s ({wall / n:.4f} wall s) per episode"
        )
        if len(set(kinds)) > 1:
            for kind in sorted(set(kinds)):
                mask = np.array([k == kind for k in kinds])
                print(f"{'':>15}{kind:>10}: {rate(failures[mask])}")
    wrapped.close()
    raw.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--domains", nargs="+", choices=sorted(DOMAINS), default=sorted(DOMAINS))
    parser.add_argument("--rounds", type=int, default=3, help="alternating raw/wrapped throughput rounds")
    parser.add_argument("--episodes", type=float, default=1.0, help="scale of the per-domain episode counts")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for name in args.domains:
        bench(DOMAINS[name](), args.rounds, args.episodes, args.seed)


if __name__ == "__main__":
    main()
