"""Add the robustness column to CartPole outcome pools, leaving x, seeds and outcomes bit-identical.

Pools built before the domains reported robustness lack it; the peer methods (cross-entropy
importance sampling, multilevel splitting) steer by it. For each block of a CartPole pool without
the column, this replays the block's 1000 episodes side by side: CartPole's own equations
(``gymnasium.envs.classic_control.cartpole.CartPoleEnv.step``, the same float64 operations in the
same order) on all episodes at once, and the agent's actions from one batched forward pass
(:meth:`advgym.engine.policies.Policy.act_batch`: each action is ``model.predict``'s, certified by a
float32 error bound or computed again for that row alone; :mod:`advgym.engine.forward`). The
robustness is the least of :func:`advgym.wrappers.cartpole.cartpole_margin` over the start and every
step, as the wrapper reports it.

Other domains (``--domain highway``) run each block again through the engine with the pool's own
policy path (:func:`extend_by_engine`), resumable block by block; ``--blocks N`` stops after the
first N blocks, a prefix that is a pool of its own (``OutcomePool.load(..., robust_prefix=True)``).

Each block is checked before it is written: every episode's C, length and return must equal the
stored ones (any episode that differs is run again through :class:`advgym.engine.rollout.RolloutEngine`
and must match there); the stored x, seeds and outcomes are written back unchanged with the new
column, atomically, so a kill loses at most the block in progress and a rerun continues. Then a
sample of episodes of the pool (all its failures, up to 100, and 100 successes) is replayed through
the engine and their robustness must equal the column's exactly.

    nice -n 10 python benchmarks/pool_robustness.py --domain cartpole
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from harness.agents import get_domain, pool_dir
from harness.outcome_pool import (
    OutcomePool,
    block_path,
    done_blocks,
    pool_env_spec,
    pool_policy,
    read_meta,
    refused_in_one_line,
    write_block,
)

from advgym.engine.policies import Policy, load_policy
from advgym.engine.rollout import RolloutEngine


def replay_block(policy: Policy, x: np.ndarray, horizon: int) -> dict[str, np.ndarray]:
    """C, length, return and robustness of CartPole episodes from each row of ``x``, side by side."""
    env = CartPoleEnv()
    tau, force_mag, gravity = env.tau, env.force_mag, env.gravity
    polemass_length, total_mass, length, masspole = env.polemass_length, env.total_mass, env.length, env.masspole
    n = len(x)
    state = [x[:, i].astype(np.float64).copy() for i in range(4)]
    margin = np.minimum(1.0 - np.abs(state[0]) / env.x_threshold, 1.0 - np.abs(state[2]) / env.theta_threshold_radians)
    alive = np.ones(n, dtype=bool)
    failure = np.zeros(n, dtype=bool)
    steps = np.zeros(n, dtype=np.int64)
    for _ in range(horizon):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        s = [v[idx] for v in state]
        obs = np.stack(s, axis=1).astype(np.float32)
        action = np.array([int(a) for a in policy.act_batch(list(obs))])
        xx, x_dot, theta, theta_dot = s
        force = np.where(action == 1, force_mag, -force_mag)
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        temp = (force + polemass_length * np.square(theta_dot) * sintheta) / total_mass
        thetaacc = (gravity * sintheta - costheta * temp) / (
            length * (4.0 / 3.0 - masspole * np.square(costheta) / total_mass)
        )
        xacc = temp - polemass_length * thetaacc * costheta / total_mass
        xx = xx + tau * x_dot
        x_dot = x_dot + tau * xacc
        theta = theta + tau * theta_dot
        theta_dot = theta_dot + tau * thetaacc
        for v, new in zip(state, (xx, x_dot, theta, theta_dot), strict=True):
            v[idx] = new
        steps[idx] += 1
        m = np.minimum(1.0 - np.abs(xx) / env.x_threshold, 1.0 - np.abs(theta) / env.theta_threshold_radians)
        margin[idx] = np.minimum(margin[idx], m)
        terminated = (xx < -env.x_threshold) | (xx > env.x_threshold)
        terminated |= (theta < -env.theta_threshold_radians) | (theta > env.theta_threshold_radians)
        failure[idx[terminated]] = True
        alive[idx[terminated]] = False
    return {"failure": failure, "length": steps, "episode_return": steps.astype(np.float64), "robustness": margin}


def extend_by_engine(directory: Path, blocks: int | None = None) -> dict[str, Any]:
    """Add robustness to the first ``blocks`` blocks (all: None) of any pool by running them again through the engine.

    The library's policy path (``load_policy``, the forward pass run directly); every
    episode's C, length and return must equal the stored ones, or nothing is written for its block.
    """
    meta = read_meta(directory)
    spec = pool_env_spec(directory, meta)
    start, written = time.perf_counter(), 0
    with RolloutEngine(pool_policy(directory, meta), spec.make, workers=1, progress=False) as engine:
        for block in sorted(done_blocks(directory))[:blocks]:
            path = block_path(directory, block)
            with np.load(path, allow_pickle=False) as data:
                if "robustness" in data.files:
                    continue
                stored = {k: data[k] for k in data.files}
            outcomes = list(engine.run(stored["x"].astype(np.float64), stored["seed"]))
            same = all(o.failure == c and o.length == n and np.float32(o.episode_return) == r
                       for o, c, n, r in zip(outcomes, stored["failure"], stored["length"], stored["episode_return"],
                                             strict=True))  # fmt: skip
            if not same:
                raise RuntimeError(f"{path}: the episodes do not replay as stored on this machine; nothing written")
            arrays = {k: stored[k] for k in ("index", "x", "seed", "failure", "episode_return", "length")}
            robustness = np.array([o.robustness for o in outcomes], dtype=np.float64)
            write_block(directory, block, {**arrays, "robustness": robustness}, float(stored["wall_time_s"]))
            written += 1
            print(f"{directory.name} block {block}: robustness written", flush=True)
    return {"pool": str(directory), "blocks_written": written, "seconds": time.perf_counter() - start}


def extend_pool(directory: Path, check: int = 100) -> dict[str, Any]:
    """Add robustness to every block of the pool at ``directory`` that lacks it; check and return a summary."""
    meta = read_meta(directory)
    if meta["env_id"] != "advgym/CartPole-v0":
        raise ValueError(f"{directory}: only CartPole pools are replayed side by side here, not {meta['env_id']}")
    horizon = int(meta.get("env_config", {}).get("horizon", 200))
    policy = load_policy(pool_policy(directory, meta))
    spec = pool_env_spec(directory, meta)
    rerun = 0
    start = time.perf_counter()
    with RolloutEngine(pool_policy(directory, meta), spec.make, workers=1, progress=False) as engine:
        for block in sorted(done_blocks(directory)):
            path = block_path(directory, block)
            with np.load(path, allow_pickle=False) as data:
                if "robustness" in data.files:
                    continue
                stored = {k: data[k] for k in data.files}
            got = replay_block(policy, stored["x"].astype(np.float64), horizon)
            robustness = got["robustness"]
            differ = np.flatnonzero(
                (got["failure"] != stored["failure"])
                | (got["length"] != stored["length"])
                | (got["episode_return"].astype(np.float32) != stored["episode_return"])
            )
            if differ.size:
                outcomes = list(engine.run(stored["x"][differ].astype(np.float64), stored["seed"][differ]))
                for i, o in zip(differ, outcomes, strict=True):
                    if o.failure != stored["failure"][i] or o.length != stored["length"][i]:
                        raise RuntimeError(f"{path}: episode {stored['index'][i]} does not replay as stored")
                    robustness[i] = o.robustness
                rerun += int(differ.size)
            arrays = {k: stored[k] for k in ("index", "x", "seed", "failure", "episode_return", "length")}
            write_block(directory, block, {**arrays, "robustness": robustness}, float(stored["wall_time_s"]))
            with np.load(path, allow_pickle=False) as data:  # what is on disk now: the old columns, bit for bit
                for k, v in arrays.items():
                    if not np.array_equal(data[k], v) or data[k].dtype != v.dtype:
                        raise RuntimeError(f"{path}: column {k} changed on rewrite")
        pool = OutcomePool.load(directory)
        assert pool.robustness is not None
        rng = np.random.default_rng(0)
        fails = np.flatnonzero(pool.failure)
        rows = np.concatenate([
            rng.choice(fails, size=min(check, len(fails)), replace=False),
            rng.choice(np.flatnonzero(~pool.failure), size=check, replace=False),
        ])  # fmt: skip
        live = np.array([o.robustness for o in engine.run(pool.x[rows], pool.seed[rows])])
    worst = float(np.max(np.abs(live - pool.robustness[rows])))
    if worst != 0.0:
        raise RuntimeError(f"{directory}: robustness differs from the live wrapper's by up to {worst:.3g}")
    bad_sign = int(np.sum(pool.robustness[pool.failure] > 0.0))
    if bad_sign:
        raise RuntimeError(f"{directory}: {bad_sign} failures with a positive robustness")
    return {"pool": str(directory), "episodes": len(pool), "rerun_through_engine": rerun,
            "checked_against_engine": len(rows), "seconds": time.perf_counter() - start}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", default="cartpole", help="cartpole: side by side; others: through the engine")
    parser.add_argument("--agent", action="append", help="only these agents (repeatable)")
    parser.add_argument("--blocks", type=int, help="other domains: only the first N blocks (a prefix is a pool)")
    args = parser.parse_args(argv)
    domain = get_domain(args.domain)
    for agent in domain.agents:
        if args.agent and agent.name not in args.agent:
            continue
        directory = pool_dir(domain.name, agent.name)
        if not (directory / "meta.json").is_file():
            continue
        if domain.name == "cartpole":
            print(extend_pool(directory), flush=True)
        else:
            print(extend_by_engine(directory, args.blocks), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(refused_in_one_line(main))
