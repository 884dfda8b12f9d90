"""The whole evaluation of one policy, as ``advgym-evaluate`` runs it: find the inputs, fit the AVF, search, estimate.

:func:`resolve_inputs` reads what a training run directory (written by
:class:`~advgym.AVFDataCallback`) says about a policy file: the env id and wrapper configuration,
the training data, and, for a checkpoint listed in ``checkpoints/index.json``, its θ. :func:`evaluate`
then runs, through one resumable engine (:mod:`advgym.engine.episode_log`), the failure search (AVF adversary,
prioritized replay, and VMC with ``compare_vmc``), the risk estimation (the AVF estimator or, with
``estimator="adaptive"``, the stratified, staged one of :mod:`advgym.estimation.stratified`; and VMC with
``compare_vmc``) or the ranking of the run's checkpoints, and returns an :class:`Evaluation`
that :mod:`advgym.report.writer` writes out. Without training data or a given AVF it first makes
continuation data from the policy itself (:mod:`advgym.data.continuation`), whose episodes count in the
evaluation's cost; an AVF that fails the quality gate (:mod:`advgym.avf.quality`) gets a
safeguarded estimate with VMC beside it from the plain fixed-budget AVF estimator (the adaptive
estimator and the anytime-valid targets run without one), and the gate's message says which.

Example:
    >>> from advgym.evaluation.pipeline import resolve_inputs, evaluate  # doctest: +SKIP
    >>> inputs = resolve_inputs("runs/cartpole/model.zip")  # doctest: +SKIP
    >>> result = evaluate(inputs, out_dir="advgym-out/cartpole", episodes=500)  # doctest: +SKIP

"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from advgym.avf.cache import avf_key, load_or_fit_avf
from advgym.avf.quality import POOR_AVF_ESTIMATION, avf_quality
from advgym.common.hashing import file_sha256
from advgym.common.output_lock import output_lock
from advgym.data.checkpoints import index_path
from advgym.data.continuation import (
    CONTINUATION_DIR,
    DEFAULT_CONTINUATION_EPISODES,
    continuation_dataset,
    unusable_reason,
)
from advgym.data.dataset import FailureDataset, atomic_write_json
from advgym.data.rundir import EvaluationInputs, default_out_dir, find_run_dir, resolve_inputs
from advgym.data.zoo import build_policy, policy_identity
from advgym.engine.envs import EnvSpec, get_initial_condition_wrapper
from advgym.engine.episode_log import CachedEngine, EpisodeLog, context_key
from advgym.engine.policies import Policy, detect_algorithm
from advgym.engine.rollout import EpisodeOutcome, RolloutEngine
from advgym.engine.sampling import check_initial_condition_names
from advgym.estimation.estimators import (
    AVFEstimator,
    Estimate,
    ProposalPlan,
    VMCEstimator,
    anytime_plan,
    run_anytime,
    vmc_estimate,
)
from advgym.estimation.selection import SelectionResult, checkpoints_from_index, fresh_seed, rank
from advgym.estimation.stratified import AdaptiveAVFEstimator, StagedPlan, has_components
from advgym.search.adversaries import AVFAdversary, PrioritizedReplayAdversary, SearchResult, VMCAdversary

__all__ = [
    "Evaluation",
    "EvaluationInputs",
    "EvaluationSettings",
    "default_out_dir",
    "evaluate",
    "find_run_dir",
    "resolve_inputs",
]

MODES = ("search", "estimate", "both", "select")
ESTIMATORS = {"avf": AVFEstimator.name, "adaptive": AdaptiveAVFEstimator.name, "cem": "cem", "cem-avf": "cem+avf",
              "ams": "ams"}  # fmt: skip
"""The risk estimators ``estimator`` names, and the name each estimate is reported under."""
PEER_ESTIMATORS = ("cem", "cem-avf", "ams")
"""The peer methods, which steer by robustness (:mod:`~advgym.estimation.cross_entropy`, ``splitting``)."""
#: Default episode budget per method (each adversary's search, each estimator), by env id: what a
#: 2-core laptop runs in a couple of minutes. Other envs get :data:`FALLBACK_EPISODES`.
DEFAULT_EPISODES = {"advgym/CartPole-v0": 500, "advgym/Highway-v0": 200, "advgym/HumanoidStand-v0": 300}
FALLBACK_EPISODES = 300
EPISODE_LOG = "episodes.jsonl"
AVF_DIR = "avf"
AVF_DATA_FILE = "avf-data.json"
"""Beside ``avf/``: its key (:func:`advgym.avf.cache.avf_key`); a rerun reuses it only under the same key."""


@dataclass(frozen=True)
class EvaluationSettings:
    """How ``advgym-evaluate`` evaluates a policy (its options, with the same names)."""

    mode: str = "both"
    """``"search"``, ``"estimate"``, ``"both"`` or ``"select"`` (rank the run's checkpoints)."""
    episodes: int | None = None
    """Episode budget per method (default: :data:`DEFAULT_EPISODES` for the env)."""
    alpha: float | str | None = None
    """The AVF estimator's exponent α; ``"pilot"`` (adaptive only): ½ in the first stage, then chosen per component
    from the stages before; None: the estimator's default (0.5 for ``"avf"``, ``"pilot"`` for ``"adaptive"``)."""
    estimator: str = "avf"
    """The risk estimator: ``"avf"`` (:class:`~advgym.estimation.estimators.AVFEstimator`) or ``"adaptive"``
    (:class:`~advgym.estimation.stratified.AdaptiveAVFEstimator`: stratified by P_X's components, in two stages)."""
    arch: str = "mlp"
    """AVF architecture to fit (``"mlp"`` or ``"dnd"``) when no AVF is given."""
    workers: int | None = None
    """Rollout worker processes (default: one per core)."""
    seed: int = 0
    """Fixes every proposal and episode seed."""
    deterministic: bool = True
    """Deterministic actions (else sampled, seeded per episode)."""
    compare_vmc: bool = False
    """Also run VMC on the same budget."""
    device: str = "cpu"
    """Torch device for the policy and the AVF."""
    backend: str = "local"
    """``"local"`` or ``"ray"``."""
    continuation_episodes: int = DEFAULT_CONTINUATION_EPISODES
    """Without training data or an AVF: episodes of the policy under exploration noise to fit the AVF on."""
    precision: float | None = None
    """Estimate until a confidence sequence certifies p to within this factor ρ (``episodes`` is the cap)."""
    certify_below: float | None = None
    """Estimate until a confidence sequence decides p < p₀ or p > p₀ at this p₀ (``episodes`` is the cap)."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"unknown mode {self.mode!r}; use one of {', '.join(MODES)}")
        if self.episodes is not None and (
            not isinstance(self.episodes, (int, np.integer)) or isinstance(self.episodes, bool) or self.episodes < 1
        ):
            raise ValueError(f"episodes must be a positive integer, got {self.episodes!r}")
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"unknown estimator {self.estimator!r}; use one of {', '.join(ESTIMATORS)}")
        if self.alpha is None:  # the estimator's own default
            object.__setattr__(self, "alpha", "pilot" if self.estimator == "adaptive" else 0.5)
        if self.alpha == "pilot":
            if self.estimator != "adaptive":
                raise ValueError("alpha 'pilot' (chosen from the first stage) needs estimator adaptive")
        elif not isinstance(self.alpha, (int, float)) or isinstance(self.alpha, bool) or not 0 < self.alpha < math.inf:
            raise ValueError(
                f"alpha must be a finite positive number (0.5 is variance-optimal for an exact AVF), got {self.alpha!r}"
            )
        n = self.continuation_episodes
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 2:
            raise ValueError(f"continuation_episodes must be an integer >= 2, got {n!r}")
        if self.precision is not None or self.certify_below is not None:
            from advgym.estimation.anytime import stopping_rule

            stopping_rule(self.precision, self.certify_below)  # a one-line ValueError for a bad target
            if self.mode not in ("estimate", "both"):
                raise ValueError(f"precision and certify_below stop the risk estimation; use mode estimate or both, "
                                 f"not {self.mode}")  # fmt: skip
        if self.estimator in PEER_ESTIMATORS and (
            self.mode not in ("estimate", "both") or self.precision is not None or self.certify_below is not None
        ):
            raise ValueError(f"estimator {self.estimator} is a fixed-budget risk estimate; use mode estimate or both, "
                             "without precision or certify_below")  # fmt: skip
        if self.estimator == "adaptive":
            if self.mode not in ("estimate", "both"):
                raise ValueError(f"estimator adaptive runs the risk estimation; use mode estimate or both, "
                                 f"not {self.mode}")  # fmt: skip
            if self.precision is not None or self.certify_below is not None:
                raise ValueError("precision and certify_below run the plain AVF estimator's confidence sequence, and "
                                 "estimator adaptive is a fixed-budget design (its stages and allocation are fixed "
                                 "by episodes); drop them or use estimator avf")  # fmt: skip

    def budget(self, env_id: str) -> int:
        """The episode budget per method for ``env_id``."""
        return int(self.episodes) if self.episodes is not None else DEFAULT_EPISODES.get(env_id, FALLBACK_EPISODES)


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
    plans: dict[str, ProposalPlan | StagedPlan] = field(default_factory=dict)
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


def running_avf(plan: ProposalPlan, confidence: float = 0.95) -> Callable[[np.ndarray], tuple[float, float, float]]:
    """Return ``running(c)``: the AVF estimate and interval after the first ``len(c)`` planned episodes."""

    def running(c: np.ndarray) -> tuple[float, float, float]:
        if len(c) == 0:
            return float("nan"), 0.0, 1.0
        est = plan.estimate(c, confidence)
        return est.p, est.ci_low, est.ci_high

    return running


def running_vmc(c: np.ndarray) -> tuple[float, float, float]:
    """Return the VMC estimate and interval after the episodes ``c``."""
    if len(c) == 0:
        return float("nan"), 0.0, 1.0
    est = vmc_estimate(c)
    return est.p, est.ci_low, est.ci_high


def _make_env(env_id: str, env_config: dict[str, Any]) -> Any:
    try:
        return EnvSpec(env_id=env_id, kwargs=env_config).make()
    except TypeError as e:  # gym.make(**config) with a keyword the env does not take
        raise ValueError(f"env {env_id} does not accept the configuration {env_config}: {e}") from e


def _saved_avf_key(out_dir: Path) -> str | None:
    """The cache key (:func:`advgym.avf.cache.avf_key`) a previous run saved beside its AVF, if any."""
    try:
        saved = json.loads((out_dir / AVF_DATA_FILE).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    key = saved.get("avf_key") if isinstance(saved, dict) else None
    return key if isinstance(key, str) else None


def _obtain_avf(
    inputs: EvaluationInputs, dataset: FailureDataset | None, out_dir: Path, arch: str, device: str, progress: bool
) -> tuple[Any, dict[str, Any]]:
    """Return the AVF to use: ``--avf``, else the one a previous run of this evaluation saved, else cached or fitted.

    A saved or cached AVF is reused only under the same key (:func:`advgym.avf.cache.avf_key`: the
    data, the trainer's settings and the advgym version).
    """
    from advgym.avf.trainer import AVF, AVFTrainer

    if inputs.avf_path is not None:
        return AVF.load(inputs.avf_path, device=device), {"source": "given", "path": str(inputs.avf_path)}
    if dataset is None or inputs.data_dir is None:
        raise ValueError(
            f"no training data for {inputs.policy} (no dataset/ in its run directory) and no AVF given; "
            "pass --data DIR (a FailureDataset) or --avf DIR"
        )
    trainer = AVFTrainer(arch, seed=0, device=device, progress=progress)
    key = avf_key(inputs.data_dir, trainer)
    saved = out_dir / AVF_DIR
    if (saved / "avf.json").is_file() and _saved_avf_key(out_dir) == key:
        return AVF.load(saved, device=device), {"source": "resumed", "path": str(saved), "key": key}
    return load_or_fit_avf(inputs.data_dir, dataset, trainer, device=device)


def evaluate(
    inputs: EvaluationInputs,
    out_dir: str | os.PathLike[str],
    settings: EvaluationSettings | None = None,
    *,
    progress: bool = True,
) -> Evaluation:
    """Run the evaluation ``settings.mode`` of ``inputs.policy``; episodes are logged to ``out_dir/episodes.jsonl``.

    Running it again with the same arguments answers the logged episodes from the log and gives
    the same result as one uninterrupted run.

    Args:
        inputs: From :func:`resolve_inputs`.
        out_dir: Output directory (the episode log and the AVF used are kept there).
        settings: What to run and how (default: :class:`EvaluationSettings`' defaults).
        progress: Show progress bars.

    Raises:
        OutputInUseError: another evaluation is writing to ``out_dir`` (see :mod:`advgym.common.output_lock`).

    """
    with output_lock(out_dir) as out:
        return _evaluate(inputs, out, EvaluationSettings() if settings is None else settings, progress)


def _evaluate(inputs: EvaluationInputs, out: Path, settings: EvaluationSettings, progress: bool) -> Evaluation:
    episodes = settings.budget(inputs.env_id)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    env = _make_env(inputs.env_id, inputs.env_config)
    wrapper = get_initial_condition_wrapper(env)
    names = tuple(wrapper.initial_condition_names)
    algorithm = detect_algorithm(inputs.policy)
    # Before any fitting: a mismatch is the user's first thing to hear.
    policy = build_policy(inputs.policy, env, deterministic=settings.deterministic, device=settings.device,
                          zoo=inputs.zoo)  # fmt: skip
    if settings.estimator == "adaptive" and not has_components(wrapper):
        raise ValueError(
            f"--estimator adaptive stratifies by the components of P_X (the wrapper's sample_components), and "
            f"{inputs.env_id} with {inputs.env_config} names none; use --estimator avf"
        )
    if settings.estimator == "adaptive":  # refused before any fitting: every stage needs an episode per component
        design = AdaptiveAVFEstimator(None)
        strata = design.component_names(wrapper.sample_components, settings.seed)
        least = design.minimum_episodes(len(strata))
        if episodes < least:
            raise ValueError(
                f"--estimator adaptive needs --episodes >= {least} on {inputs.env_id}: each of its {design.stages} "
                f"stages runs at least one episode in each of P_X's {len(strata)} components ({', '.join(strata)}); "
                f"got {episodes}"
            )
    # What the episodes depend on about the policy: its file, and rl-zoo3's observation statistics.
    identity = policy_identity(inputs.policy, inputs.zoo)
    dataset, data_dir, continuation, no_avf = None, inputs.data_dir, 0, None
    if data_dir is None and inputs.avf_path is None:  # nothing to learn the AVF from: make continuation data
        t = time.perf_counter()
        dataset = continuation_dataset(policy, EnvSpec(env_id=inputs.env_id, kwargs=inputs.env_config), out,
                                       episodes=int(settings.continuation_episodes), seed=settings.seed,
                                       deterministic=settings.deterministic, workers=settings.workers,
                                       backend=settings.backend, progress=progress, policy_key=identity,
                                       stop_early=True)  # fmt: skip
        data_dir, continuation = out / CONTINUATION_DIR, len(dataset)
        no_avf = unusable_reason(dataset)
        timings["continuation_s"] = time.perf_counter() - t
    elif data_dir is not None:
        dataset = FailureDataset.load(data_dir)
        check_initial_condition_names(dataset.initial_condition_names, names, f"the dataset {data_dir}")
    recorded = {**dataclasses.asdict(settings), "episodes": episodes}
    if settings.estimator == "avf":
        del recorded["estimator"]  # recorded when chosen: the default's report.json reads as before the option
    result = Evaluation(
        inputs, recorded, out, algorithm, file_sha256(inputs.policy), names, wrapper.sample_initial_conditions
    )
    result.wrapper = wrapper
    if dataset is not None:
        result.dataset_info = {"path": str(data_dir), "episodes": len(dataset),
                               "failures": int(dataset.failure.sum()), "meta": dataset.meta,
                               "source": "continuation" if continuation else "training"}  # fmt: skip
    timings["setup_s"] = time.perf_counter() - start
    out.mkdir(parents=True, exist_ok=True)
    if no_avf is not None:  # the policy fails nearly always or never: plain Monte Carlo answers, no AVF
        if settings.mode == "select":
            raise ValueError(f"--mode select ranks checkpoints by AVF estimates, and no AVF can be fitted: {no_avf}")
        result.avf_info = {"source": "none", "reason": no_avf}
        result.avf_quality = {"decision": "none", "reason": no_avf,
                              "message": f"No AVF was fitted: {no_avf}. Failure search and p are plain Monte Carlo "
                                         "(VMC) on the evaluation's own episodes."}  # fmt: skip
    else:  # every mode uses the AVF: search and estimation with it, selection ranks by its estimates
        t = time.perf_counter()
        avf_inputs = dataclasses.replace(inputs, data_dir=data_dir)
        avf, info = _obtain_avf(avf_inputs, dataset, out, settings.arch, settings.device, progress)
        avf.check_compatible(names, inputs.env_id)
        timings["avf_s"] = time.perf_counter() - t
        result.avf, result.avf_info = avf, info
        result.avf_quality = avf_quality(getattr(avf, "fit_report", None), _estimation(settings))
        if info["source"] != "resumed":
            avf.save(out / AVF_DIR)  # a rerun of this evaluation on the same data uses exactly this AVF
            atomic_write_json(out / AVF_DATA_FILE, {"avf_key": info.get("key")})
    with EpisodeLog(out / EPISODE_LOG) as log:
        if settings.mode == "select":
            _select(result, policy, env, log, settings, episodes, progress)
        else:
            context = context_key(identity, inputs.env_id, inputs.env_config, settings.deterministic)
            with _engine(policy, env, settings) as engine:
                cached = CachedEngine(engine, log, context, progress)
                if settings.mode in ("search", "both"):
                    _search(result, cached, dataset, episodes, settings)
                if settings.mode in ("estimate", "both"):
                    _estimate(result, cached, episodes, settings)
                _collect(result, cached)
    result.timings.update(timings)
    result.timings["total_s"] = time.perf_counter() - start
    spent = sum(len(outcomes) for outcomes in result.records.values())
    result.cost = {"continuation_episodes": continuation, "evaluation_episodes": spent,
                   "total_episodes": continuation + spent}  # fmt: skip
    # report.json's "avf" block says what the AVF cost and what the gate decided.
    result.avf_info.update({"cost": result.cost, "quality": result.avf_quality})
    return result


def _engine(policy: Policy, env: Any, settings: EvaluationSettings) -> RolloutEngine:
    return RolloutEngine(policy, env, workers=settings.workers, deterministic=settings.deterministic, progress=False,
                         backend=settings.backend)  # fmt: skip


def _collect(result: Evaluation, cached: CachedEngine) -> None:
    """Add the episodes ``cached`` ran or read from the log to ``result``."""
    result.records.update(cached.records)
    result.resumed_episodes += cached.resumed_episodes
    result.new_episodes += cached.new_episodes


def _search(
    result: Evaluation,
    cached: CachedEngine,
    dataset: FailureDataset | None,
    episodes: int,
    settings: EvaluationSettings,
) -> None:
    adversaries: list[Any] = [VMCAdversary()] if result.avf is None else [AVFAdversary(result.avf)]
    if dataset is not None and result.avf is not None:
        adversaries.append(PrioritizedReplayAdversary(dataset))
    if settings.compare_vmc and result.avf is not None:
        adversaries.append(VMCAdversary())
    for adversary in adversaries:
        t = time.perf_counter()
        with cached.phase(f"search/{adversary.name}", episodes):
            search = adversary.search(cached.engine.policy, cached.env, max_episodes=episodes, seed=settings.seed,
                                      theta=result.inputs.theta, progress=False, engine=cached)  # fmt: skip
        result.search[adversary.name] = search
        result.timings[f"search/{adversary.name}_s"] = time.perf_counter() - t


def _estimate_with(
    result: Evaluation, cached: CachedEngine, name: str, theta: Any, episodes: int, settings: EvaluationSettings
) -> tuple[Estimate, Estimate | None, Estimate | None]:
    """The AVF estimate of the engine's policy (phase ``<name>/avf``), and VMC's with ``compare_vmc`` (``/vmc``).

    When the AVF failed the quality gate the estimator runs with the paper's safeguard (Section
    4.4): half the episodes on VMC first (phase ``<name>/safeguard-vmc``), whose estimate is the one
    reported if it saw enough failures. Returns (the reported estimate, VMC's with ``compare_vmc``,
    the safeguard's VMC half). With ``estimator="adaptive"`` the estimate is :func:`_estimate_adaptive`'s,
    with a target (``precision`` or ``certify_below``) :func:`_estimate_anytime`'s.
    """
    if result.avf is None:
        return _estimate_vmc(result, cached, name, episodes, settings), None, None
    estimation = _estimation(settings)
    if estimation == "peer":
        return _estimate_peer(result, cached, name, theta, episodes, settings)
    if estimation == "adaptive":
        return _estimate_adaptive(result, cached, name, theta, episodes, settings)
    if estimation == "anytime":
        return _estimate_anytime(result, cached, name, theta, episodes, settings)
    wrapper = get_initial_condition_wrapper(cached.env)
    t = time.perf_counter()
    protect = bool(result.avf_quality.get("protect"))
    estimator = AVFEstimator(result.avf, alpha=cast(float, settings.alpha), safeguard=protect)
    n_guard = episodes // 2 if protect else 0
    plan = estimator.plan(wrapper.sample_initial_conditions, estimator.scorer(theta), episodes - n_guard,
                          settings.seed)  # fmt: skip
    result.plans[name] = plan
    guard_phase = [(f"{name}/safeguard-vmc", n_guard, running_vmc)] if n_guard else []
    phases = iter([*guard_phase, (f"{name}/avf", episodes - n_guard, running_avf(plan, estimator.confidence))])

    def evaluate(items: np.ndarray, seeds: np.ndarray) -> Any:  # each call of the estimator is one phase
        phase, total, running = next(phases)
        with cached.phase(phase, total, running):
            yield from cached.run(items, seeds)

    record = estimator.run(wrapper.sample_initial_conditions, evaluate, episodes=episodes, seed=settings.seed,
                           plan=plan)  # fmt: skip
    guard = None
    if record.safeguard is not None:  # the safeguard ran and the AVF half is reported
        guard = record.safeguard.estimate
    elif n_guard and record.method == VMCEstimator.name:  # the VMC half saw enough failures and is reported
        guard = record.estimate
    result.timings[f"{name}/avf_s"] = time.perf_counter() - t
    return record.estimate, _vmc_beside(result, cached, name, episodes, settings), guard


def _estimation(settings: EvaluationSettings) -> str | None:
    """How the risk estimation runs (a key of :data:`~advgym.avf.quality.POOR_AVF_ESTIMATION`), None for a search alone.

    ``"adaptive"`` (:func:`_estimate_adaptive`), ``"anytime"`` with a target (:func:`_estimate_anytime`),
    else ``"safeguard"``: the plain fixed-budget estimate, the only one with the safeguard.
    """
    if settings.mode == "search":
        return None
    if settings.estimator == "adaptive":
        return "adaptive"
    if settings.estimator in PEER_ESTIMATORS:
        return "peer"
    if settings.precision is not None or settings.certify_below is not None:
        return "anytime"
    return "safeguard"


def _vmc_beside(
    result: Evaluation, cached: CachedEngine, name: str, episodes: int, settings: EvaluationSettings
) -> Estimate | None:
    """VMC's estimate on the same budget (phase ``<name>/vmc``) with ``compare_vmc``, else None."""
    if not settings.compare_vmc:
        return None
    t = time.perf_counter()
    with cached.phase(f"{name}/vmc", episodes, running_vmc):
        vmc = VMCEstimator().run(get_initial_condition_wrapper(cached.env).sample_initial_conditions, cached.run,
                                 episodes=episodes, seed=settings.seed).estimate  # fmt: skip
    result.timings[f"{name}/vmc_s"] = time.perf_counter() - t
    return vmc


def _estimate_vmc(
    result: Evaluation, cached: CachedEngine, name: str, episodes: int, settings: EvaluationSettings
) -> Estimate:
    """Plain Monte Carlo's estimate (phase ``<name>/vmc``), to ``precision`` / ``certify_below`` when given: no AVF."""
    sample = get_initial_condition_wrapper(cached.env).sample_initial_conditions
    t = time.perf_counter()
    with cached.phase(f"{name}/vmc", episodes, running_vmc):
        if settings.precision is not None or settings.certify_below is not None:
            estimate = run_anytime(
                VMCEstimator(),
                sample,
                cached.run,
                episodes=episodes,
                seed=settings.seed,
                precision=settings.precision,
                certify_below=settings.certify_below,
            ).estimate
        else:
            estimate = VMCEstimator().run(sample, cached.run, episodes=episodes, seed=settings.seed).estimate
    result.timings[f"{name}/vmc_s"] = time.perf_counter() - t
    return estimate


def _estimate_adaptive(
    result: Evaluation, cached: CachedEngine, name: str, theta: Any, episodes: int, settings: EvaluationSettings
) -> tuple[Estimate, Estimate | None, None]:
    """The stratified, staged AVF estimate (phase ``<name>/avf-adaptive``), and VMC's with ``compare_vmc``.

    :class:`~advgym.estimation.stratified.AdaptiveAVFEstimator` with its defaults (two stages; α from the first unless
    ``settings.alpha`` fixes it), stratified by the components of the env's P_X; its stages run in turn in
    the one phase. Stage k's proposals depend on the outcomes of the stages before it, which a rerun reads
    from the log, so an interrupted run resumes with the same proposals and the same result. No safeguard,
    as for the anytime estimate: the estimate is unbiased and its certified bound holds for any AVF; what
    a poor AVF costs is variance, and the estimate's warnings say so.
    """
    wrapper = get_initial_condition_wrapper(cached.env)
    t = time.perf_counter()
    estimator = AdaptiveAVFEstimator(result.avf, alpha=cast("float | str", settings.alpha))
    with cached.phase(f"{name}/{estimator.name}", episodes):
        record = estimator.run(wrapper.sample_initial_conditions, cached.run, episodes=episodes, seed=settings.seed,
                               theta=theta, sample_components=wrapper.sample_components)  # fmt: skip
    result.plans[name] = StagedPlan(record.stages, estimator.describe())
    if result.avf_quality.get("protect"):
        record.estimate.warnings.append(f"the AVF failed the quality gate and {POOR_AVF_ESTIMATION['adaptive']}")
    result.timings[f"{name}/{estimator.name}_s"] = time.perf_counter() - t
    return record.estimate, _vmc_beside(result, cached, name, episodes, settings), None


def _estimate_peer(
    result: Evaluation, cached: CachedEngine, name: str, theta: Any, episodes: int, settings: EvaluationSettings
) -> tuple[Estimate, Estimate | None, None]:
    """A peer method's estimate (phase ``peer/<method>``): cross-entropy IS (from P_X, or from the AVF) or splitting.

    Both move x in the env's latent space (:class:`~advgym.estimation.peer_space.LatentSpace`) and steer by the
    episodes' robustness; their later proposals depend on earlier outcomes, which a rerun reads from
    the log, so an interrupted run resumes with the same proposals. ``episodes`` is the budget (CE)
    or the cap (splitting).
    """
    from advgym.engine.sampling import avf_scorer
    from advgym.estimation.cross_entropy import CrossEntropyEstimator
    from advgym.estimation.peer_space import LatentSpace
    from advgym.estimation.splitting import SplittingEstimator

    space = LatentSpace(get_initial_condition_wrapper(cached.env))
    method = ESTIMATORS[settings.estimator]
    t = time.perf_counter()
    with cached.phase(f"peer/{method}", episodes):
        if settings.estimator == "ams":
            record = SplittingEstimator().run(space, cached.run, seed=settings.seed, max_episodes=episodes)
        else:
            score = avf_scorer(result.avf, theta) if settings.estimator == "cem-avf" else None
            record = CrossEntropyEstimator().run(space, cached.run, episodes=episodes, seed=settings.seed, score=score)
    record.estimate.method = method
    result.timings[f"peer/{method}_s"] = time.perf_counter() - t
    return record.estimate, _vmc_beside(result, cached, name, episodes, settings), None


def _estimate_anytime(
    result: Evaluation, cached: CachedEngine, name: str, theta: Any, episodes: int, settings: EvaluationSettings
) -> tuple[Estimate, Estimate | None, None]:
    """The anytime-valid AVF estimate (phase ``<name>/avf``), and VMC's with ``compare_vmc``, each run to its target.

    No safeguard: the confidence sequence holds for any AVF, a poor one only makes it stop later.
    The plan is the same for every cap (:func:`advgym.estimation.estimators.anytime_plan`), so a rerun into the
    same output directory with a tighter precision or a larger cap answers the logged episodes from
    the log and runs only the new ones.
    """
    sample = get_initial_condition_wrapper(cached.env).sample_initial_conditions
    precision, certify_below = settings.precision, settings.certify_below
    t = time.perf_counter()
    estimator = AVFEstimator(result.avf, alpha=cast(float, settings.alpha))
    plan = anytime_plan(estimator, sample, estimator.scorer(theta), episodes, settings.seed)
    result.plans[name] = plan
    # A hedged certification mixes VMC episodes in: its running estimate is shown from its own record afterwards.
    running = running_avf(plan, estimator.confidence) if certify_below is None else None
    with cached.phase(f"{name}/avf", episodes, running):
        record = run_anytime(estimator, sample, cached.run, episodes=episodes, seed=settings.seed, plan=plan,
                             precision=precision, certify_below=certify_below)  # fmt: skip
    estimate = record.estimate
    if record.plan is not None:
        result.plans[name] = record.plan  # the episodes as they ran (a hedged run's VMC episodes have weight 1)
    if result.avf_quality.get("protect"):
        estimate.anytime.notes.append(f"the AVF failed the quality gate and {POOR_AVF_ESTIMATION['anytime']}")
    result.timings[f"{name}/avf_s"] = time.perf_counter() - t
    vmc = None
    if settings.compare_vmc:
        t = time.perf_counter()
        with cached.phase(f"{name}/vmc", episodes, running_vmc):
            vmc = run_anytime(VMCEstimator(), sample, cached.run, episodes=episodes, seed=settings.seed,
                              precision=precision, certify_below=certify_below).estimate  # fmt: skip
        result.timings[f"{name}/vmc_s"] = time.perf_counter() - t
    return estimate, vmc, None


def _estimate(result: Evaluation, cached: CachedEngine, episodes: int, settings: EvaluationSettings) -> None:
    reported, vmc, guard = _estimate_with(result, cached, "estimate", result.inputs.theta, episodes, settings)
    if result.avf is None:
        result.estimates[VMCEstimator.name] = reported
        return
    name = ESTIMATORS[settings.estimator]
    if "estimate" in result.plans:
        result.plans[name] = result.plans.pop("estimate")
    if reported is not guard:
        result.estimates[name] = reported
    if guard is not None:
        result.estimates["safeguard-vmc"] = guard
        result.avf_quality["estimate"] = {"safeguard": True, "reported": "avf" if reported is not guard else
                                          "safeguard-vmc", "safeguard_vmc": guard.to_dict()}  # fmt: skip
    if vmc is not None:
        result.estimates["vmc"] = vmc


def _select(
    result: Evaluation,
    policy: Policy,
    env: Any,
    log: EpisodeLog,
    settings: EvaluationSettings,
    episodes: int,
    progress: bool,
) -> None:
    """Rank the run's checkpoints (and the policy itself, if not among them) by their AVF estimate."""
    inputs = result.inputs
    if inputs.run_dir is None or not index_path(inputs.run_dir / "checkpoints").is_file():
        raise FileNotFoundError(
            f"--mode select ranks the checkpoints in checkpoints/index.json of {inputs.policy}'s run directory, "
            "and there is none; train with AVFDataCallback(checkpoint_freq=...)"
        )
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
        with _engine(member, env, settings) as engine:
            cached = CachedEngine(engine, log, context, progress)
            estimate, vmc, _ = _estimate_with(result, cached, phase, theta, episodes, member_settings)
            _collect(result, cached)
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
    phase = f"select/{Path(best.policy).name.removesuffix('.zip')}/reestimate"
    best.reestimate = estimate_member(Path(best.policy), best.theta, phase, fresh)
