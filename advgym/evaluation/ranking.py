"""``--mode select``: rank a training run's checkpoints by their AVF estimates, and estimate the winner again."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from advgym.common.hashing import file_sha256
from advgym.data.checkpoints import index_path
from advgym.data.rundir import EvaluationInputs
from advgym.data.zoo import build_policy
from advgym.engine.envs import EnvLike
from advgym.engine.episode_log import CachedEngine, EpisodeLog, context_key
from advgym.engine.policies import Policy
from advgym.estimation import Estimate, SelectionResult
from advgym.estimation.selection import checkpoints_from_index, fresh_seed, rank
from advgym.evaluation.estimate import estimate_policy
from advgym.evaluation.result import Evaluation, collect_episodes
from advgym.evaluation.settings import EvaluationSettings, rollout_engine

__all__ = ["check_selectable", "rank_checkpoints"]


def check_selectable(inputs: EvaluationInputs) -> None:
    """Refuse ``--mode select`` for a policy whose run directory lists no checkpoints (before any episode runs)."""
    if inputs.run_dir is None or not index_path(inputs.run_dir / "checkpoints").is_file():
        raise FileNotFoundError(
            f"--mode select ranks the checkpoints in checkpoints/index.json of {inputs.policy}'s run directory, "
            "and there is none; train with AVFDataCallback(checkpoint_freq=...)"
        )


def rank_checkpoints(
    result: Evaluation,
    policy: Policy,
    env: EnvLike,
    log: EpisodeLog,
    settings: EvaluationSettings,
    episodes: int,
    progress: bool,
) -> None:
    """Rank the run's checkpoints (and the policy itself, if not among them) by their AVF estimate."""
    inputs = result.inputs
    check_selectable(inputs)
    assert inputs.run_dir is not None
    paths, thetas = checkpoints_from_index(inputs.run_dir / "checkpoints")
    candidates: list[tuple[Path, np.ndarray | None]] = list(zip(paths, thetas, strict=True))
    if all(p.resolve() != inputs.policy.resolve() for p in paths):
        candidates.append((inputs.policy, inputs.theta))
    results = []

    def estimate_member(path: Path, theta: Any, phase: str, member_settings: EvaluationSettings) -> Estimate:
        same = path.resolve() == inputs.policy.resolve()
        member = policy if same else build_policy(path, env, deterministic=settings.deterministic,
                                                  device=settings.device)  # fmt: skip
        context = context_key(file_sha256(path), inputs.env_id, inputs.env_config, settings.deterministic)
        t = time.perf_counter()
        with rollout_engine(member, env, settings) as engine:
            cached = CachedEngine(engine, log, context, progress)
            estimate, vmc, _ = estimate_policy(result, cached, phase, theta, episodes, member_settings)
            collect_episodes(result, cached)
        if vmc is not None:
            result.selection_vmc[phase.removeprefix("select/")] = vmc
        result.timings[f"{phase}_s"] = time.perf_counter() - t
        return estimate

    for i, (path, theta) in enumerate(candidates):
        estimate = estimate_member(path, theta, f"select/{path.name.removesuffix('.zip')}", settings)
        results.append(SelectionResult(0, i, path, theta, estimate))
    result.selection = rank(results, seed=settings.seed)
    # The winner's own estimate is biased low (the smallest of several noisy estimates won): estimate it
    # again on fresh episodes (seeds from a stream the ranking never used), the number to report for it.
    best = result.selection[0]
    fresh = dataclasses.replace(settings, seed=fresh_seed(settings.seed))
    phase = f"select/{best.path.name.removesuffix('.zip')}/reestimate"
    best.reestimate = estimate_member(best.path, best.theta, phase, fresh)
