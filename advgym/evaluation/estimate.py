"""The risk estimation phase of an evaluation: the AVF estimate (fixed, adaptive or anytime) or a peer's, and VMC's."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, cast

import numpy as np

from advgym.avf.quality import POOR_AVF_ESTIMATION
from advgym.engine.envs import get_initial_condition_wrapper
from advgym.engine.episode_log import CachedEngine
from advgym.estimation.estimates import Estimate, vmc_estimate
from advgym.estimation.estimators import AVFEstimator, VMCEstimator
from advgym.estimation.proposal import ProposalPlan
from advgym.estimation.stopping import anytime_plan, run_anytime
from advgym.estimation.stratified import AdaptiveAVFEstimator, StagedPlan
from advgym.evaluation.result import Evaluation
from advgym.evaluation.settings import ESTIMATORS, PEER_ESTIMATORS, EvaluationSettings

__all__ = ["estimate_policy", "estimate_risk", "estimation_path", "running_avf", "running_vmc"]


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


def estimate_policy(
    result: Evaluation, cached: CachedEngine, name: str, theta: Any, episodes: int, settings: EvaluationSettings
) -> tuple[Estimate, Estimate | None, Estimate | None]:
    """The AVF estimate of the engine's policy (phase ``<name>/avf``), and VMC's with ``compare_vmc`` (``/vmc``).

    When the AVF failed the quality gate every episode runs as plain Monte Carlo instead
    (:func:`_estimate_poor_avf`, phase ``<name>/safeguard-vmc``), and that estimate is reported.
    Returns (the reported estimate, VMC's with ``compare_vmc``, the poor AVF's VMC estimate or None).
    With ``estimator="adaptive"`` the estimate is :func:`_estimate_adaptive`'s, with a target
    (``precision`` or ``certify_below``) :func:`_estimate_anytime`'s.
    """
    estimation = estimation_path(settings)
    if estimation == "peer":  # cem and ams need no AVF (cem-avf without one is refused before)
        return _estimate_peer(result, cached, name, theta, episodes, settings)
    if result.avf is None:
        return _estimate_vmc(result, cached, name, episodes, settings), None, None
    if estimation == "adaptive":
        return _estimate_adaptive(result, cached, name, theta, episodes, settings)
    if estimation == "anytime":
        return _estimate_anytime(result, cached, name, theta, episodes, settings)
    if result.avf_quality.get("protect"):  # the AVF failed the gate, decided on the continuation or training data
        guard = _estimate_poor_avf(result, cached, name, episodes, settings)
        return guard, _vmc_beside(result, cached, name, episodes, settings), guard
    wrapper = get_initial_condition_wrapper(cached.env)
    t = time.perf_counter()
    estimator = AVFEstimator(result.avf, alpha=cast(float, settings.alpha))
    plan = estimator.plan(wrapper.sample_initial_conditions, estimator.scorer(theta), episodes, settings.seed)
    result.plans[name] = plan
    with cached.phase(f"{name}/avf", episodes, running_avf(plan, estimator.confidence)):
        record = estimator.run(wrapper.sample_initial_conditions, cached.run, episodes=episodes, seed=settings.seed,
                               plan=plan)  # fmt: skip
    result.timings[f"{name}/avf_s"] = time.perf_counter() - t
    return record.estimate, _vmc_beside(result, cached, name, episodes, settings), None


def _estimate_poor_avf(
    result: Evaluation, cached: CachedEngine, name: str, episodes: int, settings: EvaluationSettings
) -> Estimate:
    """Plain Monte Carlo on every estimation episode (phase ``<name>/safeguard-vmc``): the answer for a POOR AVF.

    The rule (docs/statistics.md, "Never worse than plain Monte Carlo"): an AVF that failed the quality
    gate on its held-out data is not used to weight episodes; the whole budget goes to VMC, whose
    Clopper-Pearson interval is reported. The gate is decided before these episodes run, on other data,
    so the interval keeps its coverage.
    """
    t = time.perf_counter()
    with cached.phase(f"{name}/safeguard-vmc", episodes, running_vmc):
        guard = VMCEstimator().run(get_initial_condition_wrapper(cached.env).sample_initial_conditions, cached.run,
                                   episodes=episodes, seed=settings.seed).estimate  # fmt: skip
    guard.method = "vmc (poor AVF)"
    guard.warnings.append("the AVF failed the quality gate, so every estimation episode ran as plain Monte Carlo "
                          "and its Clopper-Pearson interval is reported")  # fmt: skip
    result.timings[f"{name}/safeguard-vmc_s"] = time.perf_counter() - t
    return guard


def estimation_path(settings: EvaluationSettings) -> str | None:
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


def estimate_risk(result: Evaluation, cached: CachedEngine, episodes: int, settings: EvaluationSettings) -> None:
    reported, vmc, guard = estimate_policy(result, cached, "estimate", result.inputs.theta, episodes, settings)
    if result.avf is None and estimation_path(settings) != "peer":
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
