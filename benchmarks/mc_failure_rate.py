"""Plain Monte Carlo failure rate of a policy under its domain's P_X, with a Clopper-Pearson interval.

The numbers in README's "Committed agents" table come from this script:

    python benchmarks/mc_failure_rate.py examples/agents/humanoid/model.zip --episodes 2000
    python benchmarks/mc_failure_rate.py examples/agents/highway/model.zip --episodes 500

x ~ P_X is drawn with ``np.random.default_rng(seed)`` from the env's default configuration (or
``--env-config``); episode i runs with ``episode_seeds(seed, n)[i]``.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np

import advgym
from advgym.envs import get_initial_condition_wrapper, make_env
from advgym.estimates import clopper_pearson
from advgym.rollout import RolloutEngine, episode_seeds
from advgym.rundir import resolve_inputs


class _Factory:
    def __init__(self, env_id: str, config: dict) -> None:
        self.env_id, self.config = env_id, config

    def __call__(self) -> gym.Env:
        import advgym  # noqa: F401

        return gym.make(self.env_id, **self.config)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policy", help="SB3 .zip inside a run directory (the env id is read from its dataset)")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--env-config", default="{}", help="JSON gym.make kwargs (default: the domain's defaults)")
    args = parser.parse_args()
    env_id = resolve_inputs(args.policy).env_id
    factory = _Factory(env_id, json.loads(args.env_config))
    wrapper = get_initial_condition_wrapper(make_env(factory))
    xs = wrapper.sample_initial_conditions(args.episodes, np.random.default_rng(args.seed))
    start = time.time()
    with RolloutEngine(args.policy, factory, workers=args.workers) as engine:
        failures = sum(o.failure for o in engine.run(xs, episode_seeds(args.seed, args.episodes)))
    low, high = clopper_pearson(failures, args.episodes)
    print(
        f"{args.policy} on {env_id} {wrapper.config()}: p = {failures / args.episodes:.4g} "
        f"({failures}/{args.episodes}), 95% CI [{low:.3g}, {high:.3g}], seed {args.seed}, "
        f"{time.time() - start:.0f} s, advgym {advgym.__version__}"
    )


if __name__ == "__main__":
    main()
