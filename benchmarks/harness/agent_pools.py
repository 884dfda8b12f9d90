"""What the failure-search and risk-estimation benchmarks share: agents with their pools, training data and AVFs.

For each agent of a domain whose pool exists: the pool (P_X := uniform over it, p exact), the
agent's training data (its run's dataset up to the agent's timestep), an AVF fitted on that data
only, and the AVF's f(x, θ_agent) at every pool entry, θ_agent = (the agent's progress, noise 0).
The AVF fit is seeded, so the same pools give the same numbers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from advgym.avf.trainer import AVFTrainer
from advgym.data.dataset import FailureDataset
from harness.agents import POOLS, REPO, Domain, agent_info, training_data
from harness.outcome_pool import OutcomePool, pool_policy


@dataclass
class AgentPool:
    """One agent under test, ready for replay."""

    domain: str
    name: str
    pool: OutcomePool
    info: dict[str, Any]
    """``agent_info`` fields (policy, run_dir, dataset, progress, noise, timesteps), from the pool's meta."""
    train: FailureDataset
    avf: Any = None
    fit_seconds: float = 0.0
    scores: np.ndarray | None = None
    """f(x, θ_agent) at every pool entry."""
    score_seconds: float = 0.0

    @property
    def theta(self) -> np.ndarray:
        return np.array([float(self.info["progress"]), 0.0])

    @property
    def p(self) -> float:
        return self.pool.p

    @property
    def seconds_per_episode(self) -> float:
        """Measured cost of one episode with the library's policy (``load_policy``), from the pool's meta."""
        meta = self.pool.meta
        if "seconds_per_episode" in meta:
            return float(meta["seconds_per_episode"])
        # A pool still being built has no verification run yet: its builder's wall time per episode.
        return self.pool.wall_time_s / max(len(self.pool), 1)


def load_agents(
    domain: Domain, pools_root: Path = POOLS, min_failures: int = 1, complete_only: bool = True
) -> list[AgentPool]:
    """The domain's agents whose pools exist and hold at least ``min_failures`` failures.

    With ``complete_only`` (default) a pool still being built (its contiguous prefix short of the size
    rule in its ``meta.json``) is left out, so the tables only use pools whose p is known to ±15%.
    """
    agents = []
    for agent in domain.agents:
        directory = pools_root / domain.name / agent.name
        if not (directory / "meta.json").is_file():
            continue
        try:
            pool = OutcomePool.load(directory)
        except ValueError:
            continue
        if pool.failures < min_failures or (complete_only and not is_complete(pool)):
            continue
        info = pool_agent_info(pool)
        agents.append(AgentPool(domain.name, agent.name, pool, info, training_data(info)))
    return agents


def pool_agent_info(pool: OutcomePool) -> dict[str, Any]:
    """The agent's policy, run, dataset and θ, read from one place: its run's checkpoint index (``agent_info``).

    The pool's ``meta.json`` records the same fields when it is built; a pool whose record disagrees with
    the index (a run that was extended after the pool was built changes every checkpoint's progress) is
    an error, not a silent choice between the two.
    """
    info = agent_info(pool_policy(pool.directory, pool.meta))
    stale = {k: (pool.meta.get(k), v) for k, v in info.items() if pool.meta.get(k) != v}
    if stale:
        raise ValueError(f"pool {pool.directory}: meta.json disagrees with the run's checkpoint index on "
                         f"{stale} (meta, index); correct meta.json from agents.agent_info")  # fmt: skip
    return info


def is_complete(pool: OutcomePool) -> bool:
    """Whether the pool meets its size rule: max_episodes, or min_episodes and min_failures."""
    meta = pool.meta
    if len(pool) >= meta.get("max_episodes", float("inf")):
        return True
    return len(pool) >= meta.get("min_episodes", 0) and pool.failures >= meta.get("min_failures", 0)


def fit_avf(
    agent: AgentPool, arch: str = "mlp", seed: int = 0, max_steps: int | None = None, save_dir: Path | None = None
) -> None:
    """Fit the agent's AVF on its training data only and score every pool entry at θ_agent.

    ``max_steps`` None keeps :class:`~advgym.avf.trainer.AVFTrainer`'s default (early stopping decides).
    """
    start = time.perf_counter()
    agent.avf = AVFTrainer(arch, seed=seed, max_steps=max_steps).fit(agent.train)
    agent.fit_seconds = time.perf_counter() - start
    start = time.perf_counter()
    agent.scores = np.asarray(agent.avf.predict(agent.pool.x, agent.theta), dtype=np.float64)
    agent.score_seconds = time.perf_counter() - start
    if save_dir is not None:
        agent.avf.save(save_dir / agent.domain / agent.name / f"avf-{arch}")


def fitted(agents: list[AgentPool], arch: str = "mlp", seed: int = 0, max_steps: int | None = None) -> list[AgentPool]:
    """The agents with an AVF: each one without is fitted (:func:`fit_avf`); one that cannot be is left out.

    An AVF cannot be fitted on training data of one class only (e.g. an agent that failed in every
    training episode); such an agent is named on stdout and left out of the tables.
    """
    out = []
    for agent in agents:
        if agent.avf is None:
            try:
                fit_avf(agent, arch, seed, max_steps)
            except ValueError as e:
                print(f"[{agent.domain}/{agent.name}] left out of the tables: {e}", flush=True)
                continue
        out.append(agent)
    return out


def fit_report(agent: AgentPool) -> dict[str, Any]:
    """The AVF's held-out metrics on its own training data, plus its AUC on the pool (the agent under test)."""
    from advgym.avf.trainer import roc_auc

    report = getattr(agent.avf, "fit_report", None)
    out = report.to_dict() if report is not None else {}
    assert agent.scores is not None
    out["pool_auc"] = roc_auc(agent.pool.failure, agent.scores)
    out["fit_seconds"] = agent.fit_seconds
    return out


def relative(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(REPO))
    except ValueError:
        return str(path)
