"""Plain Monte Carlo failure rate of a policy under its domain's P_X, with a Clopper-Pearson interval.

The numbers in README's "Committed agents" table come from this script:

    python benchmarks/mc_failure_rate.py examples/agents/humanoid/model.zip --episodes 2000
    python benchmarks/mc_failure_rate.py examples/agents/highway/model.zip --episodes 500

It is :class:`advgym.VMCEstimator` on the policy's env (the env id from its run directory, the
domain's default configuration or ``--env-config``): the same seed draws the same x and episode
seeds as ``VMCEstimator().estimate(policy, env, episodes=..., seed=...)``.
"""

from __future__ import annotations

import argparse
import json
import time

import advgym
from advgym.data.rundir import resolve_inputs
from advgym.engine.envs import EnvSpec, get_initial_condition_wrapper
from advgym.estimation.estimators import VMCEstimator


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policy", help="SB3 .zip inside a run directory (the env id is read from its dataset)")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--env-config", default="{}", help="JSON gym.make kwargs (default: the domain's defaults)")
    args = parser.parse_args()
    env_id = resolve_inputs(args.policy).env_id
    spec = EnvSpec(env_id=env_id, kwargs=json.loads(args.env_config))
    config = get_initial_condition_wrapper(spec.make()).config()
    start = time.time()
    est = VMCEstimator().estimate(args.policy, spec.make, episodes=args.episodes, seed=args.seed, workers=args.workers)
    print(
        f"{args.policy} on {env_id} {config}: p = {est.p:.4g} ({est.failures}/{est.episodes}), "
        f"95% CI [{est.ci_low:.3g}, {est.ci_high:.3g}], seed {args.seed}, {time.time() - start:.0f} s, "
        f"advgym {advgym.__version__}"
    )


if __name__ == "__main__":
    main()
