"""What one evaluation produced: :class:`Evaluation`, which :mod:`advgym.report` writes out."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from advgym.data.rundir import EvaluationInputs
from advgym.engine.episode import EpisodeOutcome
from advgym.engine.episode_log import CachedEngine
from advgym.estimation import Estimate, Plan, SelectionResult
from advgym.search.adversaries import SearchResult

__all__ = ["Evaluation", "collect_episodes"]


@dataclass
class Evaluation:
    """Everything one evaluation produced, for :mod:`advgym.report.writer` to write."""

    inputs: EvaluationInputs
    settings: dict[str, Any]
    out_dir: Path
    algorithm: str
    policy_sha256: str
    initial_condition_names: tuple[str, ...]
    sample: Callable[[int, np.random.Generator], np.ndarray]
    """P_X of the env."""
    avf: Any = None
    avf_info: dict[str, Any] = field(default_factory=dict)
    dataset_info: dict[str, Any] = field(default_factory=dict)
    search: dict[str, SearchResult] = field(default_factory=dict)
    estimates: dict[str, Estimate] = field(default_factory=dict)
    plans: dict[str, Plan] = field(default_factory=dict)
    """The AVF estimator's proposal plan per estimate (acceptance of each episode), for running estimates; for the
    adaptive estimator, the stages it ran (:class:`~advgym.estimation.stratified.StagedPlan`)."""
    selection: list[SelectionResult] = field(default_factory=list)
    selection_vmc: dict[str, Estimate] = field(default_factory=dict)
    records: dict[str, list[EpisodeOutcome]] = field(default_factory=dict)
    """Every episode of each phase, in the phase's order."""
    timings: dict[str, float] = field(default_factory=dict)
    resumed_episodes: int = 0
    new_episodes: int = 0
    avf_quality: dict[str, Any] = field(default_factory=dict)
    """The quality gate's decision on the AVF (:func:`advgym.avf.quality.avf_quality`) and how the estimate ran."""
    cost: dict[str, int] = field(default_factory=dict)
    """Episodes spent: ``continuation_episodes`` (the AVF's data), ``evaluation_episodes``, ``total_episodes``."""
    wrapper: Any = None
    """The env's InitialConditionWrapper (its space, names, units, P_X components)."""
    failure_modes: Any = None
    """:func:`advgym.report.failure_modes.failure_modes_of`'s result, once computed."""
    p_by_component: Any = None
    """:func:`advgym.report.components.components_of`'s result, once computed."""


def collect_episodes(result: Evaluation, cached: CachedEngine) -> None:
    """Add the episodes ``cached`` ran or read from the log to ``result``."""
    result.records.update(cached.records)
    result.resumed_episodes += cached.resumed_episodes
    result.new_episodes += cached.new_episodes
