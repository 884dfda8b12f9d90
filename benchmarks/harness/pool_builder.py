"""Build outcome pools: run an agent once on each of N initial conditions from P_X, store (x, seed, C, return, length).

One command per domain builds (or resumes) the pools of all its agents, cheapest first::

    nohup env PRIORITY_JOB=1 python benchmarks/build_pool.py --domain cartpole --part 0/2 &
    nohup env PRIORITY_JOB=1 python benchmarks/build_pool.py --domain cartpole --part 1/2 &

Each process runs the blocks ``b`` with ``b % K == k`` (``--part k/K``) through a
:class:`~advgym.engine.rollout.RolloutEngine` (``--workers`` processes each) and writes every finished
block atomically, so any number of builders can share a pool, be killed at any time and be
restarted (in this or a later session) to continue where they stopped: the blocks are fixed by
the pool seed (:mod:`harness.outcome_pool`). A pool is complete when its contiguous prefix has
``min_episodes`` episodes and ``min_failures`` failures (or ``max_episodes``; see :mod:`harness.agents`).
When it is, the builder replays every failure and a sample of successes through ``model.predict``
itself (``load_policy(..., direct=False)``, ``--verify``), checks they repeat exactly, and records the
seconds per episode of that path in ``meta.json``. A finished pool made on another machine is
checked on this one, building nothing, with ``--reverify POOL ...`` (see :func:`reverify`).

A single agent outside the domain table: ``--policy ZIP --env ID --out DIR --episodes N``. The
rare-regime benchmark's pools, one per P_X component of each final agent (``agents.RARE``)::

    nohup python benchmarks/build_pool.py --domain highway --rare &
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from advgym.wrappers import EnvSource

from advgym.common.hashing import file_sha256
from advgym.common.versions import build as build_info
from advgym.common.versions import build_differences, versions
from advgym.engine.envs import EnvSpec, get_initial_condition_wrapper
from advgym.engine.policies import load_policy
from advgym.engine.rollout import RolloutEngine
from harness.agents import RARE, REPO, Agent, agent_info, get_agent, get_domain, pool_dir
from harness.outcome_pool import (
    META_FILE,
    OutcomePool,
    block_inputs,
    done_blocks,
    pool_policy,
    read_meta,
    refused_in_one_line,
    write_block,
    write_meta,
)


def prepare(directory: Path, env_id: str, agent: Agent, seed: int, block_size: int) -> dict[str, Any]:
    """Write meta.json for a new pool, or check an existing one was built with the same agent and settings."""
    info = agent_info(agent.policy)
    digest = file_sha256(REPO / info["policy"])
    wanted = {"env_id": env_id, "policy_sha256": digest, "seed": seed, "block_size": block_size}
    if (directory / META_FILE).is_file():
        meta = read_meta(directory)
        # Pools built before env_kwargs existed ran the domain's defaults.
        for key, value in {**wanted, "env_kwargs": agent.env_config}.items():
            if meta.get(key, {} if key == "env_kwargs" else None) != value:
                raise ValueError(
                    f"pool {directory} was built with {key}={meta.get(key)!r}, not {value!r}; "
                    "use another --out directory (or delete the pool to rebuild it)"
                )
        # The same policy file may have moved (a final model kept as a checkpoint of a longer run) or
        # been re-tagged (rescale_progress): its θ and paths follow the agent, not the first build.
        current = {"agent": agent.name, **info, "min_episodes": agent.min_episodes,
                   "min_failures": agent.min_failures, "max_episodes": agent.max_episodes}  # fmt: skip
        if any(meta.get(k) != v for k, v in current.items()):
            meta.update(current)
            write_meta(directory, meta)
        return meta
    env = EnvSpec(env_id=env_id, kwargs=agent.env_config).make()
    wrapper = get_initial_condition_wrapper(env)
    meta = {
        **wanted,
        "env_kwargs": agent.env_config,
        "agent": agent.name,
        **info,
        "initial_condition_names": list(wrapper.initial_condition_names),
        "env_config": wrapper.config() if hasattr(wrapper, "config") else {},
        "x_dtype": "float32",
        "x_note": "x drawn from P_X in float64, rounded to float32, and run from the rounded value",
        "min_episodes": agent.min_episodes,
        "min_failures": agent.min_failures,
        "max_episodes": agent.max_episodes,
        "versions": versions(python=True),
        "build": build_info(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    env.close()
    directory.mkdir(parents=True, exist_ok=True)
    write_meta(directory, meta)
    return meta


def is_complete(directory: Path, meta: dict[str, Any]) -> bool:
    """Whether the pool's contiguous prefix satisfies its size rule."""
    if 0 not in done_blocks(directory):
        return False
    pool = OutcomePool.load(directory)
    if len(pool) >= meta["max_episodes"]:
        return True
    return len(pool) >= meta["min_episodes"] and pool.failures >= meta["min_failures"]


def next_block(directory: Path, part: int, parts: int, running: set[int]) -> int:
    done = done_blocks(directory) | running
    block = part
    while block in done:
        block += parts
    return block


def build(
    directory: Path, env_id: str, agent: Agent, seed: int = 0, block_size: int = 1000, part: int = 0, parts: int = 1,
    workers: int = 1, fast: bool = True, verify: int = 50, fixed_blocks: int | None = None,
) -> OutcomePool:  # fmt: skip
    """Build (or continue) one pool; return it (its contiguous prefix) when complete."""
    meta = prepare(directory, env_id, agent, seed, block_size)
    policy = load_policy(pool_policy(directory, meta), direct=fast)
    path = "the forward pass run directly" if fast else "model.predict"
    print(f"[{agent.name}] pool {directory} (policy {meta['policy']}, {path})", flush=True)
    spec = EnvSpec(env_id=env_id, kwargs=agent.env_config)
    with RolloutEngine(policy, spec.make, workers=workers, progress=False) as engine:
        wrapper = get_initial_condition_wrapper(engine.env)
        while True:
            if fixed_blocks is None and is_complete(directory, meta):
                break
            block = next_block(directory, part, parts, set())
            if fixed_blocks is not None and block >= fixed_blocks:
                break
            if fixed_blocks is None and block * block_size >= meta["max_episodes"]:
                break
            x, seeds = block_inputs(wrapper, seed, block, block_size)
            start = time.perf_counter()
            outcomes = list(engine.run(x, seeds))
            wall = time.perf_counter() - start
            arrays = {
                "index": np.arange(block * block_size, (block + 1) * block_size),
                "x": x,
                "seed": seeds,
                "failure": np.array([o.failure for o in outcomes]),
                "episode_return": np.array([o.episode_return for o in outcomes]),
                "length": np.array([o.length for o in outcomes]),
            }
            if all(o.robustness is not None for o in outcomes):
                arrays["robustness"] = np.array([o.robustness for o in outcomes], dtype=np.float64)
            assert np.array_equal(np.array([o.initial_condition for o in outcomes]), x.astype(np.float64))
            write_block(directory, block, arrays, wall)
            print(f"[{agent.name}] block {block}: {int(arrays['failure'].sum())} failures, "
                  f"{wall / block_size * 1e3:.1f} ms/episode", flush=True)  # fmt: skip
    pool = OutcomePool.load(directory)
    print(f"[{agent.name}] {pool.summary()}", flush=True)
    verified = read_meta(directory).get("verification", {}).get("pool_episodes", 0)
    if verify and part == 0 and verified < len(pool):
        record_verification(directory, pool, env_id, verify, seed)
    return pool


def record_verification(
    directory: Path, pool: OutcomePool, env_id: str, successes: int, seed: int, failures: int = 100,
    after_build: bool = True,
) -> dict[str, Any]:  # fmt: skip
    """Replay up to ``failures`` failures and ``successes`` random successes with ``model.predict``; store the check.

    The check joins ``meta["verifications"]`` (one entry per build, replacing this build's). With
    ``after_build`` (the check of a pool just built or grown) it also becomes ``meta["verification"]`` and
    sets the library path's ``seconds_per_episode``, which the benchmark tables use; a re-verification
    leaves both as they were.
    """
    rng = np.random.default_rng([seed, 99])
    fails = np.flatnonzero(pool.failure)
    fails = rng.choice(fails, size=min(failures, len(fails)), replace=False) if len(fails) else fails
    oks = np.flatnonzero(~pool.failure)
    oks = rng.choice(oks, size=min(successes, len(oks)), replace=False)
    rows = np.sort(np.concatenate([fails, oks]))
    meta = read_meta(directory)
    start = time.perf_counter()
    read = EnvSource(env_config=f"{directory / META_FILE}: env_kwargs")  # the kwargs a data file names: no code
    spec = EnvSpec(env_id=env_id, kwargs=meta.get("env_kwargs") or {}, source=read)
    reference = load_policy(pool_policy(directory, meta), direct=False)
    with RolloutEngine(reference, spec.make, workers=1, progress=False) as engine:
        outcomes = list(engine.run(pool.x[rows], pool.seed[rows]))
    wall = time.perf_counter() - start
    mismatch = [int(pool.index[r]) for r, o in zip(rows, outcomes, strict=True)
                if o.failure != pool.failure[r] or o.length != pool.length[r]]  # fmt: skip
    steps = int(sum(o.length for o in outcomes))
    check = {
        "pool_episodes": len(pool),
        "replayed": len(rows),
        "failures_replayed": len(fails),
        "mismatches": mismatch,
        "policy": "advgym.engine.policies.load_policy (model.predict)",
        "seconds_per_step": wall / max(steps, 1),
        "load_average": os.getloadavg()[0],
        "cpus": os.cpu_count(),
        "build": build_info(),  # exact replay is a property of this build: tests/test_benchmarks.py gates on it
    }
    # The first check stays as "verification"; "verifications" holds one entry per build the pool was replayed
    # on, and exact replay is promised on a build whose entry has no mismatch.
    if after_build and ("verification" not in meta or meta["verification"].get("pool_episodes", 0) < len(pool)):
        meta["verification"] = check
    others = [v for v in meta.get("verifications", []) if build_differences(v.get("build"), check["build"])]
    entry = {k: check[k] for k in ("build", "replayed", "failures_replayed", "mismatches")}
    meta["verifications"] = [*others, {**entry, "date": time.strftime("%Y-%m-%d", time.gmtime())}]
    if after_build:
        meta["seconds_per_episode"] = float(wall / max(steps, 1) * pool.length.mean())
        meta["builder_seconds_per_episode"] = pool.wall_time_s / len(pool)
    write_meta(directory, meta)
    print(f"[{directory.name}] verification on this build: {len(rows)} replayed ({len(fails)} failures), "
          f"{len(mismatch)} mismatches, {wall:.1f} s", flush=True)  # fmt: skip
    return check


def reverify(directory: Path, successes: int, failures: int) -> None:
    """Replay a sample of a committed pool on this build and record it in its ``meta.json`` (nothing else changes).

    A pool already checked on this very build keeps its check. One that cannot be replayed here (its
    policy file is gone or is not the file the pool was built with) records why instead, under
    ``verifications`` with this build, so its meta still names the build that looked at it.
    """
    meta = read_meta(directory)
    here = build_info()
    if any(
        not build_differences(v.get("build"), here) and "unverifiable" not in v for v in meta.get("verifications", [])
    ):
        print(f"[{directory.name}] already verified on this build", flush=True)
        return
    policy = pool_policy(directory, meta)
    reason = None
    if not policy.is_file():
        reason = f"its policy {meta['policy']} is not in the repository"
    elif file_sha256(policy) != meta.get("policy_sha256"):
        reason = f"{meta['policy']} is no longer the policy file the pool was built with (sha256 differs)"
    if reason is None:
        record_verification(directory, OutcomePool.load(directory), meta["env_id"], successes, meta.get("seed", 0),
                            failures=failures, after_build=False)  # fmt: skip
        return
    others = [v for v in meta.get("verifications", []) if build_differences(v.get("build"), here)]
    meta["verifications"] = [*others, {"build": here, "unverifiable": reason,
                                       "date": time.strftime("%Y-%m-%d", time.gmtime())}]  # fmt: skip
    write_meta(directory, meta)
    print(f"[{directory.name}] cannot be re-verified: {reason}", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--domain", help="build the pools of every agent of this domain (see agents.py)")
    parser.add_argument("--agent", action="append", help="only these agents of the domain (repeatable)")
    parser.add_argument("--rare", action="store_true", help="with --domain: its per-component pools (agents.RARE)")
    parser.add_argument("--policy", help="a single policy zip (with --env, --out)")
    parser.add_argument("--env", help="env id for --policy")
    parser.add_argument("--out", help="pool directory for --policy")
    parser.add_argument("--episodes", type=int, help="fixed pool size (rounded up to whole blocks)")
    parser.add_argument("--min-failures", type=int, default=None, help="override the agents' min_failures")
    parser.add_argument("--seed", type=int, default=None, help="pool seed (default: the domain's, else 0)")
    parser.add_argument("--block-size", type=int, default=None)
    parser.add_argument("--part", default="0/1", help="k/K: this process runs blocks b with b %% K == k")
    parser.add_argument("--workers", type=int, default=1, help="rollout worker processes per builder")
    parser.add_argument("--no-fast", action="store_true", help="act through model.predict, not the direct forward pass")
    parser.add_argument("--verify", type=int, default=50, help="successes replayed to check the pool (0: skip)")
    parser.add_argument("--verify-failures", type=int, default=100, help="failures replayed to check the pool")
    parser.add_argument(
        "--reverify",
        nargs="+",
        type=Path,
        metavar="POOL",
        help="build nothing: replay a sample of these finished pools on this build (--verify successes, "
        "--verify-failures failures) and record it in their meta.json (pools of another machine)",
    )
    args = parser.parse_args(argv)
    if args.reverify:
        for directory in args.reverify:
            reverify(directory, args.verify, args.verify_failures)
        return 0
    try:
        part, parts = (int(v) for v in args.part.split("/"))
        if not 0 <= part < parts:
            raise ValueError
    except ValueError:
        parser.error(f"--part must be k/K with 0 <= k < K, got {args.part!r}")
    jobs: list[tuple[Path, str, Agent, int, int]] = []
    if args.policy:
        if not (args.env and args.out):
            parser.error("--policy needs --env and --out")
        agent = Agent(Path(args.policy).stem, args.policy, min_episodes=args.episodes or 20_000)
        jobs.append((Path(args.out), args.env, agent, args.seed or 0, args.block_size or 1000))
    elif args.domain:
        domain = get_domain(args.domain)
        if args.rare:
            domain = replace(domain, agents=RARE[domain.name])
        agents = [get_agent(domain, a) for a in args.agent] if args.agent else list(domain.agents)
        for agent in agents:
            if not (REPO / agent.policy).is_file():
                print(f"[{agent.name}] skipped: {agent.policy} does not exist yet", flush=True)
                continue
            seed = domain.pool_seed if args.seed is None else args.seed
            jobs.append((pool_dir(domain.name, agent.name), domain.env_id, agent, seed,
                         args.block_size or domain.block_size))  # fmt: skip
    else:
        parser.error("give --domain or --policy")
    for directory, env_id, agent, seed, block_size in jobs:
        if args.min_failures is not None:
            agent = replace(agent, min_failures=args.min_failures)
        fixed = None if args.episodes is None else -(-args.episodes // block_size)
        build(directory, env_id, agent, seed, block_size, part, parts, args.workers, not args.no_fast,
              args.verify, fixed)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(refused_in_one_line(main))
