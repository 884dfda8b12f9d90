"""The risk estimation phase of an evaluation: one table of estimators (:data:`ESTIMATION`) and one phase runner.

:data:`ESTIMATION` says, for each ``estimator`` setting (and ``"vmc"``, the estimate without an AVF), how its
:class:`~advgym.estimation.Estimator` is built and which phase of the episode log its episodes run in;
:func:`run_estimator` runs any of them on the evaluation's engine, fixed-budget or to a target
(``precision``, ``certify_below``), with the running estimate its plan gives while the episodes run.
A rerun into the same output directory answers the logged episodes from the log: the plans and
proposals are fixed by the seed (and, for the adaptive designs, by the logged outcomes before them).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from advgym.avf.quality import POOR_AVF_ESTIMATION
from advgym.engine.envs import get_initial_condition_wrapper
from advgym.engine.episode_log import CachedEngine
from advgym.engine.sampling import AVFLike, Theta
from advgym.estimation import (
    AdaptiveAVFEstimator,
    AVFEstimator,
    CrossEntropyEstimator,
    Estimate,
    EstimationRecord,
    Estimator,
    Plan,
    Seam,
    SplittingEstimator,
    VMCEstimator,
    vmc_estimate,
)
from advgym.evaluation.result import Evaluation
from advgym.evaluation.settings import ESTIMATORS, EvaluationSettings

__all__ = [
    "ESTIMATION",
    "POOR_AVF_WARNING",
    "Method",
    "estimate_policy",
    "estimate_risk",
    "estimation_path",
    "method_key",
    "run_estimator",
    "running_estimate",
    "running_vmc",
]

Running = Callable[[np.ndarray], tuple[float, float, float]]
"""``running(c)``: the estimate and interval after the episodes ``c`` (shown while a phase runs)."""


@dataclass(frozen=True)
class Method:
    """How the evaluation runs one ``estimator`` setting."""

    build: Callable[[AVFLike | None, EvaluationSettings], Estimator]
    """``build(avf, settings)``: the estimator."""
    phase: str
    """The phase its episodes run in (``{name}``: the estimate's name, ``estimate`` or a checkpoint's)."""
    poor_avf: str
    """What it does with an AVF that failed the quality gate (a key of
    :data:`~advgym.avf.quality.POOR_AVF_ESTIMATION`)."""


def _alpha(settings: EvaluationSettings) -> float:
    assert isinstance(settings.alpha, (int, float))  # EvaluationSettings fixes it for the plain estimator
    return float(settings.alpha)


ESTIMATION: dict[str, Method] = {
    "vmc": Method(lambda avf, s: VMCEstimator(), "{name}/vmc", "safeguard"),
    "poor-avf": Method(lambda avf, s: VMCEstimator(), "{name}/safeguard-vmc", "safeguard"),
    "avf": Method(lambda avf, s: AVFEstimator(avf, alpha=_alpha(s)), "{name}/avf", "safeguard"),
    "adaptive": Method(
        lambda avf, s: AdaptiveAVFEstimator(avf, alpha=s.alpha or "pilot"), "{name}/avf-adaptive", "adaptive"
    ),
    "cem": Method(lambda avf, s: CrossEntropyEstimator(), "peer/cem", "peer"),
    "cem-avf": Method(lambda avf, s: CrossEntropyEstimator(avf), "peer/cem+avf", "peer"),
    "ams": Method(lambda avf, s: SplittingEstimator(), "peer/ams", "peer"),
}
"""Each ``estimator`` setting and how the evaluation runs it; ``"vmc"`` is the estimate without an AVF, and
``"poor-avf"`` the plain AVF estimator's with an AVF that failed the quality gate (:func:`method_key`)."""
POOR_AVF_WARNING = (
    "the AVF failed the quality gate, so every estimation episode ran as plain Monte Carlo and its Clopper-Pearson "
    "interval is reported"
)


def method_key(settings: EvaluationSettings, has_avf: bool, protect: bool) -> str:
    """The :data:`ESTIMATION` entry the risk estimate runs: the setting's, or the rule's answer in its place.

    The rule ("Never worse than plain Monte Carlo", docs/statistics.md), fixed before the episodes it
    decides on: without an AVF the estimate is VMC's (cem and ams need none; cem-avf without one is
    refused before); with an AVF that failed the quality gate (decided on the continuation or training
    data, not on these episodes), the plain fixed-budget AVF estimator gives way to VMC on every
    episode, whose Clopper-Pearson interval is reported. The adaptive, anytime-valid and peer
    estimates keep a poor AVF: their bounds hold for any AVF, and their estimate says what it costs.
    """
    path = estimation_path(settings)
    if not has_avf and path != "peer":
        return "vmc"
    if protect and path == "safeguard":
        return "poor-avf"
    return settings.estimator


def estimation_path(settings: EvaluationSettings) -> str | None:
    """What the risk estimation does with a poor AVF (a key of :data:`~advgym.avf.quality.POOR_AVF_ESTIMATION`).

    None for a search alone; ``"anytime"`` for the AVF estimator run to a target, else its table entry's.
    """
    if settings.mode == "search":
        return None
    if settings.estimator == "avf" and (settings.precision is not None or settings.certify_below is not None):
        return "anytime"
    return ESTIMATION[settings.estimator].poor_avf


def running_estimate(plan: Plan, confidence: float = 0.95) -> Running:
    """``running(c)``: the plan's estimate and interval after its first ``len(c)`` episodes."""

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


def run_estimator(
    result: Evaluation,
    cached: CachedEngine,
    estimator: Estimator,
    phase: str,
    theta: Theta,
    episodes: int,
    settings: EvaluationSettings,
    plan_as: str | None = None,
) -> EstimationRecord:
    """Run ``estimator`` on the engine in ``phase``: fixed-budget, or to the settings' target.

    The plan it fixes ahead (the AVF estimator's) shows the running estimate while the episodes run
    (VMC's is its failure fraction; a design that adapts to its outcomes shows none), and is kept in
    ``result.plans[plan_as]`` with the plan the episodes ran with.
    """
    wrapper = get_initial_condition_wrapper(cached.env)
    seam = Seam(wrapper.sample_initial_conditions, cached.run, score=estimator.scorer(theta),
                sample_components=wrapper.sample_components, wrapper=wrapper)  # fmt: skip
    anytime = settings.precision is not None or settings.certify_below is not None
    t = time.perf_counter()
    plan = estimator.plan_ahead(seam, episodes=episodes, seed=settings.seed, anytime=anytime)
    if plan_as is not None and plan is not None:
        result.plans[plan_as] = plan
    running: Running | None = running_vmc if isinstance(estimator, VMCEstimator) else None
    if plan is not None and settings.certify_below is None:  # a hedged run mixes VMC in: shown from its record
        running = running_estimate(plan, estimator.confidence)
    with cached.phase(phase, episodes, running):
        record = estimator.execute(seam, episodes=episodes, seed=settings.seed, plan=plan,
                                   precision=settings.precision, certify_below=settings.certify_below)  # fmt: skip
    if plan_as is not None and record.plan is not None:
        result.plans[plan_as] = record.plan  # the episodes as they ran (a hedged run's VMC episodes have weight 1)
    result.timings[f"{phase}_s"] = time.perf_counter() - t
    return record


def _poor_avf_noted(estimate: Estimate, path: str) -> Estimate:
    """``estimate`` with what a poor AVF means for it, when the estimate itself does not show it."""
    said = f"the AVF failed the quality gate and {POOR_AVF_ESTIMATION[path]}"
    if path == "anytime" and estimate.anytime is not None:
        return estimate.replace(anytime=dataclasses.replace(estimate.anytime, notes=(*estimate.anytime.notes, said)))
    if path == "adaptive":
        return estimate.replace(warnings=[said])
    return estimate


def estimate_policy(
    result: Evaluation, cached: CachedEngine, name: str, theta: Theta, episodes: int, settings: EvaluationSettings
) -> tuple[Estimate, Estimate | None, Estimate | None]:
    """The estimate of the engine's policy (phase :attr:`Method.phase`), and VMC's with ``compare_vmc`` (``/vmc``).

    :func:`method_key` chooses what runs. Returns (the reported estimate, VMC's with ``compare_vmc``, the
    poor AVF's VMC estimate or None).
    """
    protect = result.avf is not None and bool(result.avf_quality.get("protect"))
    key = method_key(settings, result.avf is not None, protect)
    method = ESTIMATION[key]
    record = run_estimator(result, cached, method.build(result.avf, settings), method.phase.format(name=name),
                           theta, episodes, settings, plan_as=None if key in ("vmc", "poor-avf") else name)  # fmt: skip
    estimate, guard = record.estimate, None
    path = estimation_path(settings)
    if key == "poor-avf":
        estimate = guard = estimate.replace(method="vmc (poor AVF)", warnings=[POOR_AVF_WARNING])
    elif protect and path is not None:
        estimate = _poor_avf_noted(estimate, path)
    vmc = None
    if settings.compare_vmc and key != "vmc":
        vmc = run_estimator(result, cached, VMCEstimator(), f"{name}/vmc", theta, episodes, settings).estimate
    return estimate, vmc, guard


def estimate_risk(result: Evaluation, cached: CachedEngine, episodes: int, settings: EvaluationSettings) -> None:
    """The evaluation's risk estimate (``result.estimates``, under the method's name) and what came with it."""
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
