"""Plain Monte Carlo failure rate of a policy under its domain's P_X, with a Clopper-Pearson interval.

The numbers in README's "Committed agents" table come from this script:

    python benchmarks/mc_failure_rate.py examples/agents/humanoid/model.zip --episodes 2000
    python benchmarks/mc_failure_rate.py examples/agents/highway/model.zip --episodes 500

It is :class:`advgym.VMCEstimator` on the policy's env (the env id from its run directory, the
domain's default configuration or ``--env-config``): the same seed draws the same x and episode
seeds as ``VMCEstimator().estimate(policy, env, episodes=..., seed=...)``. A policy in an rl-zoo3 run
folder runs on the env its ``args.yml`` names, with its ``env_kwargs`` and ``vecnormalize.pkl``, as
``advgym-evaluate`` runs it (the independent check of docs/results/external-policies.md):

    python benchmarks/mc_failure_rate.py logs/ppo/Humanoid-v5_1/Humanoid-v5.zip --episodes 1000 --seed 1 \
        --workers 2 --json benchmarks/results/zoo/ppo-humanoid-mc.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import advgym
from advgym.data.rundir import resolve_inputs
from advgym.data.zoo import build_policy
from advgym.engine.envs import EnvSpec, get_initial_condition_wrapper
from advgym.estimation import RolloutOptions, VMCEstimator


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policy", help="SB3 .zip inside a run directory (the env id is read from its dataset)")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--env-config", default=None, help="JSON gym.make kwargs (default: the domain's defaults; "
                        "for an rl-zoo3 folder, its env_kwargs)")  # fmt: skip
    parser.add_argument("--env", default=None, help="the env id, when the policy's folder does not say")
    parser.add_argument("--json", default=None, help="also write the estimate to this JSON file")
    args = parser.parse_args()
    given = json.loads(args.env_config) if args.env_config is not None else None
    inputs = resolve_inputs(args.policy, env=args.env, env_config=given)
    kwargs = inputs.env_config if given is not None or inputs.zoo is not None else {}
    spec = EnvSpec(env_id=inputs.env_id, kwargs=kwargs)
    env = spec.make()
    config = get_initial_condition_wrapper(env).config()
    policy = build_policy(args.policy, env, zoo=inputs.zoo)  # as advgym-evaluate builds it
    start = time.time()
    est = VMCEstimator().estimate(
        policy, spec.make, episodes=args.episodes, seed=args.seed, rollout=RolloutOptions(workers=args.workers)
    )
    wall = time.time() - start
    print(
        f"{args.policy} on {inputs.env_id} {config}: p = {est.p:.4g} ({est.failures}/{est.episodes}), "
        f"95% CI [{est.ci_low:.3g}, {est.ci_high:.3g}], seed {args.seed}, {wall:.0f} s, "
        f"advgym {advgym.__version__}"
    )
    if args.json is not None:
        record = {"policy": args.policy, "env_id": inputs.env_id, "env_config": kwargs, "seed": args.seed,
                  "episodes": est.episodes, "failures": est.failures, "p": est.p, "ci_low": est.ci_low,
                  "ci_high": est.ci_high, "wall_s": wall, "advgym": advgym.__version__}  # fmt: skip
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
