"""The benchmark's domains and agents: which policy files, their θ, their training data, how big a pool.

An agent is a policy file from a run directory written by an ``examples/train_*.py`` script:
``<run>/model.zip`` (the final agent, progress 1) or ``<run>/checkpoints/ckpt-*.zip`` (tagged with
its progress and timesteps in ``checkpoints/index.json``). Its training data is ``<run>/dataset``
restricted to the episodes recorded up to its timestep, which is all the prioritized-replay and
AVF adversaries may use for it.

Pool sizes: a pool is built until it holds at least ``min_episodes`` episodes *and*
``min_failures`` failures (so p is known to ≈ ±1/√min_failures, ±14% at 55), or ``max_episodes``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from advgym.data.checkpoints import index_path, read_index
from advgym.data.dataset import FailureDataset

REPO = Path(__file__).resolve().parents[2]
POOLS = REPO / "benchmarks" / "pools"
RESULTS = REPO / "benchmarks" / "results"  # the committed tables and figures


@dataclass(frozen=True)
class Agent:
    """One agent under test."""

    name: str
    policy: str
    """Policy zip, relative to the repository root."""
    min_episodes: int = 20_000
    min_failures: int = 55
    max_episodes: int = 400_000
    env_config: dict[str, Any] = field(default_factory=dict)
    """``gym.make`` keyword arguments of the pool's P_X (e.g. ``{"hard_fraction": 1.0}``: one component)."""


@dataclass(frozen=True)
class Domain:
    """A benchmark domain: an env id, its agents and its pool settings."""

    name: str
    env_id: str
    agents: tuple[Agent, ...]
    block_size: int = 1000
    pool_seed: int = 0
    n_candidates: int = 1000
    """n0 of the AVF adversary (Table 2 varies it by 10×)."""
    notes: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def _run_agents(
    run: str, prefix: str, checkpoints: tuple[int, ...] | None, final_min_failures: int = 55, **limits: int
) -> tuple[Agent, ...]:
    """The final model and the given checkpoints (None: every checkpoint in the run's index.json, if any)."""
    if checkpoints is None:
        directory = REPO / run / "checkpoints"
        entries = read_index(directory) if index_path(directory).is_file() else []
        checkpoints = tuple(e.timesteps for e in entries if e.progress < 1.0)
    agents = [
        Agent(f"{prefix}-ckpt{t // 1000:03d}k", f"{run}/checkpoints/ckpt-{t:09d}.zip", **limits) for t in checkpoints
    ]
    final = Agent(f"{prefix}-final", f"{run}/model.zip", **{**limits, "min_failures": final_min_failures})
    return (*agents, final)


DOMAINS: dict[str, Domain] = {
    # PPO seed 0, 100k steps; checkpoints every 20k steps. p (lead, 100k episodes each): final 2.3e-4,
    # 80k 6.7e-4, 60k 2.2e-3, 40k 4.5e-3, 20k 6.2e-3.
    "cartpole": Domain(
        "cartpole",
        "advgym/CartPole-v0",
        # The final agent's pool stops at 50 failures (p ≈ 1.6e-4 needs ≈ 310k episodes).
        _run_agents("examples/agents/cartpole", "s0", (20_000, 40_000, 60_000, 80_000), final_min_failures=50),
        block_size=1000,
    ),
    # PPO seed 0, 80k steps, trained with collision_reward -50 and hard_fraction 0.2 (evaluated under
    # the default P_X). n0 = 100 keeps 10·n0 candidates per search episode well inside the pool.
    "highway": Domain(
        "highway",
        "advgym/Highway-v0",
        _run_agents("examples/agents/highway", "s0", (10_000, 40_000)),
        block_size=200,
        n_candidates=100,
    ),
    "humanoid": Domain(
        "humanoid",
        "advgym/HumanoidStand-v0",
        # PPO seed 0, 6M steps (3M at a constant learning rate, then 3M annealed to 0), trained under
        # horizon 300 / 10 % hard shoves and evaluated under the default P_X (200 steps, 1 %).
        # ckpt 250k fell in 1198 of its first 1200 episodes (p ≈ 1: nothing to search for), so its
        # pool stops at 1000 episodes; the others follow the usual rule.
        tuple(
            replace(a, min_episodes=1000) if a.name == "s0-ckpt250k" else a
            for a in _run_agents("examples/agents/humanoid", "s0", None)
        ),
        block_size=200,
        # n0 = 200, not the paper's 10,000: a search with n candidates is Algorithm 2 only while
        # N >= 100 n (search_costs.candidates_for); 10,000 on these 20,000-episode pools made every
        # step the pool's global argmax of f (≈ 4 entries decided the cost). 10,000 needs 10^6 episodes.
        n_candidates=200,
    ),
    # A stock env: PPO seed 0, 200k steps, SB3's defaults, on InvertedDoublePendulum-v5 itself
    # (examples/train_stock_ppo.py), its training recorded on the stock env; p = 0.0021 from 10,000 stock-env
    # episodes. The pool stops at 30 failures (≈ 14,000 episodes of 1,000 steps); n0 = 100 as on highway.
    "idp": Domain(
        "idp",
        "advgym/StockLocomotion-v0",
        (
            Agent(
                "s0-final",
                "examples/agents/idp_ppo_s0/model.zip",
                min_episodes=10_000,
                min_failures=30,
                env_config={"env_id": "InvertedDoublePendulum-v5"},
            ),
        ),
        block_size=500,
        n_candidates=100,
    ),
}


def _component_agents(run: str, prefix: str, max_benign: int) -> tuple[Agent, ...]:
    """The final agent of ``run`` under each P_X component alone: ``hard_fraction`` 1 (hard) and 0 (benign).

    Pools of these two make the rare-regime benchmark's P_X at any hard fraction exact (a
    :class:`~outcome_pool.MixturePool` of them), and the benign one can be made long enough for the
    rare failures without spending most episodes on the hard component.
    """
    policy = f"{run}/model.zip"
    return (
        Agent(
            f"{prefix}-final@hard", policy, min_episodes=1000, max_episodes=20_000, env_config={"hard_fraction": 1.0}
        ),
        Agent(
            f"{prefix}-final@benign",
            policy,
            min_episodes=5000,
            max_episodes=max_benign,
            env_config={"hard_fraction": 0.0},
        ),
    )


RARE: dict[str, tuple[Agent, ...]] = {
    "cartpole": _component_agents("examples/agents/cartpole", "s0", max_benign=400_000),
    "highway": (
        *_component_agents("examples/agents/highway", "s0", max_benign=100_000),
        # PPO 200k steps, seed 0, with and without the AVF curriculum (benchmarks/hardening_ablation.py).
        *_component_agents("examples/agents/highway_hardened_s0", "highway_hardened_s0", max_benign=100_000),
        *_component_agents("examples/agents/highway_plain_s0", "highway_plain_s0", max_benign=100_000),
    ),
    "humanoid": (
        *_component_agents("examples/agents/humanoid", "s0", max_benign=100_000),
        # PPO 6M steps, seed 0, the committed recipe trained under the evaluation's own P_X.
        *_component_agents("examples/agents/humanoid_evalpx_s0", "evalpx_s0", max_benign=100_000),
        # The same recipe, budget and seed with the AVF curriculum (α = 1 and 2) or 10 % hard shoves in
        # training; their hard pools show which shoves some agent survives (pool_overlap.py).
        *_component_agents("examples/agents/humanoid_curriculum_s0", "curriculum_s0", max_benign=100_000),
        *_component_agents("examples/agents/humanoid_curriculum_a2_s0", "curriculum_a2_s0", max_benign=100_000),
        *_component_agents("examples/agents/humanoid_hard10_s0", "hard10_s0", max_benign=100_000),
    ),
}
"""The rare-regime benchmark's agents (``benchmarks/rare_regime.py``): final agents, one pool per P_X component
(``<prefix>-final@hard`` and ``@benign``)."""


def get_domain(name: str) -> Domain:
    if name not in DOMAINS:
        raise ValueError(f"unknown domain {name!r}; use one of {sorted(DOMAINS)}")
    return DOMAINS[name]


def get_agent(domain: Domain, name: str) -> Agent:
    for agent in domain.agents:
        if agent.name == name:
            return agent
    raise ValueError(f"domain {domain.name} has no agent {name!r}; its agents are {[a.name for a in domain.agents]}")


def pool_dir(domain: str, agent: str) -> Path:
    return POOLS / domain / agent


def agent_info(policy: str | Path) -> dict[str, Any]:
    """θ, timesteps, run directory and dataset of the agent whose zip is ``policy`` (see the module docstring)."""
    path = Path(policy)
    if not path.is_absolute():
        path = REPO / path
    if not path.is_file():
        raise FileNotFoundError(f"policy file {path} does not exist")
    if path.parent.name == "checkpoints":
        run = path.parent.parent
        entry = next((e for e in read_index(path.parent) if e.name == path.name), None)
        if entry is None:
            raise ValueError(f"{path.name} is not listed in {index_path(path.parent)}")
        progress, timesteps, noise = entry.progress, entry.timesteps, entry.noise
    else:
        run = path.parent
        config = json.loads((run / "config.json").read_text()) if (run / "config.json").is_file() else {}
        progress, noise = 1.0, 0.0
        timesteps = int(config.get("total_timesteps", 0))
    dataset = run / "dataset"
    return {
        "policy": _relative(path),
        "run_dir": _relative(run),
        "dataset": _relative(dataset) if dataset.is_dir() else None,
        "progress": progress,
        "noise": noise,
        "timesteps": timesteps,
    }


def _relative(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(REPO))
    except ValueError:
        return str(path.resolve())


def training_data(info: dict[str, Any]) -> FailureDataset:
    """The agent's training data: its run's dataset up to the agent's timestep (all of it for a final model)."""
    if info.get("dataset") is None:
        raise FileNotFoundError(f"agent {info['policy']} has no training dataset beside it (run_dir/dataset)")
    path = Path(info["dataset"])
    data = FailureDataset.load(path if path.is_absolute() else REPO / path)
    if info["timesteps"] <= 0 or info["progress"] >= 1.0:
        return data
    return data.subset(np.asarray(data.timestep) <= int(info["timesteps"]))
