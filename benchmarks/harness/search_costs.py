"""Failure search on outcome pools: each adversary's episodes to its first failure, by lookup.

Prioritized replay's list comes from the training data, so its episodes run for real (cached).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from advgym.common.hashing import file_sha256
from advgym.engine.episode import episode_seeds
from advgym.engine.rollout import RolloutEngine
from advgym.search.adversaries import Adversary, AVFAdversary, PrioritizedReplayAdversary, SearchResult
from harness.agent_pools import AgentPool
from harness.agents import REPO
from harness.outcome_pool import SearchSeam


def replay_outcomes(agent: AgentPool, seeds: list[int], env_id: str) -> tuple[PrioritizedReplayAdversary, np.ndarray]:
    """The PR adversary and C of the replay list per search seed, up to its first failure (run for real, cached)."""
    adversary = PrioritizedReplayAdversary(agent.train)
    directory = agent.pool.directory
    cache = None if directory is None else directory / "replay.npz"
    key = f"{file_sha256(REPO / agent.info['policy'])}:{len(agent.train)}:{agent.info['timesteps']}"
    if cache is not None and cache.is_file():
        with np.load(cache, allow_pickle=False) as data:
            if str(data["key"]) == key and set(seeds) <= set(data["seeds"].tolist()):
                row = {int(s): i for i, s in enumerate(data["seeds"])}
                return adversary, data["failure"][[row[s] for s in seeds]]
    replay = adversary.replay_list
    outcomes = np.zeros((len(seeds), len(replay)), dtype=bool)
    if len(replay):
        with RolloutEngine(REPO / agent.info["policy"], env_id, workers=1, progress=False) as engine:
            for i, s in enumerate(seeds):
                # The search stops at its first failure, so later entries are never needed: they stay
                # False (a humanoid agent's list holds ~10^4 training failures).
                for k, o in enumerate(engine.run(replay, episode_seeds(s, len(replay)))):
                    outcomes[i, k] = o.failure
                    if o.failure:
                        break
    if cache is not None:
        np.savez_compressed(cache, key=np.asarray(key), seeds=np.asarray(seeds), failure=outcomes)
    return adversary, outcomes


def pool_search(adversary: Adversary, agent: AgentPool, seed: int, extra: np.ndarray | None = None) -> SearchResult:
    """The library's search (``adversary.run``) on the agent's pool, by lookup; the budget is the whole pool.

    ``extra``: C of the PR adversary's replay list for this search seed (run for real), proposed
    as the entries after the pool's.
    """
    pool = agent.pool
    if extra is not None:
        n = len(pool)
        adversary = adversary.with_replay_items(np.arange(n, n + len(extra)))  # type: ignore[attr-defined]
        seam = SearchSeam(pool.failure, extra=lambda item, _seed: bool(extra[item - n]))
    else:
        seam = pool.search_seam()
    score = pool.scorer(agent.scores) if agent.scores is not None else None
    budget = len(pool) + (0 if extra is None else len(extra))
    return adversary.run(seam.sample, seam.evaluate, max_episodes=budget, seed=seed, score=score, lookahead=1)


MIN_POOL_PER_CANDIDATE = 100
"""A pool of N supports n candidates per search episode when N >= 100 n (≈ 2N/n >= 200 entries share the argmax)."""


def candidates_for(pool_size: int, n0: int) -> int:
    """The n an agent's table uses: n0, or less where the pool holds fewer than 100·n0 entries."""
    return max(1, min(n0, pool_size // MIN_POOL_PER_CANDIDATE))


def avf_search_cost(agent: AgentPool, n: int, seeds: list[int]) -> dict[str, Any]:
    """Mean episodes to the first failure of the AVF adversary with n candidates over ``seeds`` (by lookup)."""
    adversary = AVFAdversary(None, n_candidates=n)
    start = time.perf_counter()
    episodes = np.array([pool_search(adversary, agent, s).episodes for s in seeds])
    return {
        "n_candidates": n,
        "mean_episodes": float(episodes.mean()),
        "std_error": float(episodes.std(ddof=1) / np.sqrt(len(episodes))) if len(episodes) > 1 else 0.0,
        "median_episodes": float(np.median(episodes)),
        "searches": len(seeds),
        "candidates_per_search_over_pool": float(n * episodes.mean() / len(agent.pool)),
        "replay_seconds": time.perf_counter() - start,
    }
