"""The evaluation's plots (PNG, matplotlib's Agg canvas; no display and no global backend change).

* ``estimate.png`` — the failure-probability estimate and its interval against episodes, computed
  from the per-episode outcomes (AVF and, when compared, VMC).
* ``avf_scores.png`` — the distribution of AVF scores f(x, θ) over P_X, with the scores of the
  initial conditions tried and of those that failed.

:func:`running_curve` is also what ``report.json`` stores as each estimate's ``"running"`` value;
:mod:`advgym.report.writer` imports it and :func:`write_plots` from here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from advgym.estimation import Plan, StagedPlan, vmc_estimate
from advgym.evaluation.result import Evaluation
from advgym.report.failure_modes import report_draws

COLORS = {"avf": "tab:blue", "avf-adaptive": "tab:green", "vmc": "tab:orange"}
_SCORE_STREAM = 41  # P_X draws for the score histogram: np.random.default_rng([seed, _SCORE_STREAM])


def running_curve(
    failure: np.ndarray, plan: Plan | None = None, points: int = 60, confidence: float = 0.95
) -> dict[str, list]:
    """Return the estimate and interval after the first t episodes, for ~``points`` log-spaced t up to all.

    With ``plan`` (an AVF estimator's :class:`~advgym.estimation.proposal.ProposalPlan`) the importance-sampling
    estimate from the plan's acceptance values, else VMC's. The last point is the final estimate. The
    adaptive estimator's :class:`~advgym.estimation.stratified.StagedPlan` has an estimate only at the end of
    each stage, so its curve has one point per stage.
    """
    c = np.asarray(failure, dtype=bool)
    if len(c) == 0:
        return {"episodes": [], "p": [], "ci_low": [], "ci_high": []}
    if isinstance(plan, StagedPlan):
        ts = np.array([t for t in plan.stage_ends if t <= len(c)], dtype=int)
    else:
        ts = np.unique(np.geomspace(1, len(c), num=min(points, len(c))).round().astype(int))
    curve: dict[str, list] = {"episodes": [], "p": [], "ci_low": [], "ci_high": []}
    for t in ts:
        est = plan.estimate(c[:t], confidence) if plan is not None else vmc_estimate(c[:t], confidence)
        curve["episodes"].append(int(t))
        curve["p"].append(est.p)
        curve["ci_low"].append(est.ci_low)
        curve["ci_high"].append(est.ci_high)
    return curve


def _save(fig: Figure, path: Path) -> str:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return str(path)


def plot_estimates(result: Evaluation, path: Path) -> str | None:
    """Plot the running estimate with its interval against episodes, per estimator (None without estimates)."""
    curves = {}
    for name, est in result.estimates.items():
        outcomes = result.records.get(f"estimate/{name}", [])
        if not outcomes:  # a peer method (cross-entropy, splitting): its estimate is no running mean
            continue
        c = np.array([o.failure for o in outcomes], dtype=bool)
        curves[name] = (running_curve(c, result.plans.get(name), points=200, confidence=est.confidence), est)
    if not curves:
        return None
    # Rare failures (a final upper end below 5%) are shown on a log scale, where p = 0 has no place: the
    # estimate is drawn from its first positive value and the interval's lower end clipped to a floor.
    late_high = [np.array(c["ci_high"])[np.array(c["episodes"]) >= max(1, c["episodes"][-1] // 10)] for c, _ in
                 curves.values()]  # fmt: skip
    top = max(float(h.max()) for h in late_high)
    final_high = max(c["ci_high"][-1] for c, _ in curves.values())
    log_scale = 0.0 < final_high < 0.05
    positive = [v for c, _ in curves.values() for v in (*c["p"], *c["ci_low"], *c["ci_high"]) if v > 0]
    floor = min(positive) / 3 if positive else 1e-6
    fig = Figure(figsize=(7, 4.2))
    ax = fig.add_subplot()
    for name, (curve, est) in curves.items():
        t = np.array(curve["episodes"])
        p, low, high = (np.array(curve[k], dtype=np.float64) for k in ("p", "ci_low", "ci_high"))
        if log_scale:
            p, low = np.where(p > 0, p, np.nan), np.maximum(low, floor)
        color = COLORS.get(name, None)
        marker = "o" if isinstance(result.plans.get(name), StagedPlan) else None  # one point per stage
        ax.plot(t, p, color=color, marker=marker,
                label=f"{name}: p = {est.p:.3g} [{est.ci_low:.3g}, {est.ci_high:.3g}]")  # fmt: skip
        ax.fill_between(t, low, high, color=color, alpha=0.2, linewidth=0)
    ax.set_xscale("log")
    if log_scale:
        ax.set_yscale("log")
        ax.set_ylim(floor, min(1.0, 100 * final_high))
    else:
        ax.set_ylim(0.0, min(1.0, 1.15 * top) if top > 0 else 1.0)
    ax.set_xlabel("episodes")
    ax.set_ylabel("estimated failure probability")
    conf = round(100 * next(iter(result.estimates.values())).confidence)
    ax.set_title(f"{result.inputs.policy.name} on {result.inputs.env_id}: estimate and {conf}% interval")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize="small")
    return _save(fig, path)


def plot_avf_scores(result: Evaluation, path: Path, samples: int = 20_000) -> str | None:
    """Histogram of log10 f(x, θ) over P_X, with the tried and the failing initial conditions' scores."""
    if result.avf is None:
        return None
    samples = report_draws(result.wrapper, samples)
    rng = np.random.default_rng([result.settings["seed"], _SCORE_STREAM])
    theta = result.inputs.theta
    scores = np.log10(result.avf.predict(result.sample(samples, rng), theta))
    outcomes = [o for phase, records in result.records.items() if not phase.startswith("select/") for o in records]
    tried = np.log10(result.avf.predict(np.array([o.initial_condition for o in outcomes]), theta)) if outcomes else None
    everything = scores if tried is None else np.concatenate([scores, tried])
    bins = np.linspace(everything.min(), everything.max(), 50).tolist()
    fig = Figure(figsize=(7, 4.2))
    ax = fig.add_subplot()
    ax.hist(scores, bins=bins, density=True, color="0.75", label=f"P_X ({samples} draws)")
    if tried is not None:
        failed = np.array([o.failure for o in outcomes], dtype=bool)
        ax.hist(tried, bins=bins, density=True, histtype="step", color="tab:blue", linewidth=1.5,
                label=f"tried ({len(tried)})")  # fmt: skip
        ymin = ax.get_ylim()[1] * -0.06
        ax.plot(tried, np.full(len(tried), ymin), "|", color="tab:blue", alpha=0.4, markersize=8)
        if failed.any():
            ax.hist(tried[failed], bins=bins, density=True, histtype="step", color="tab:red", linewidth=1.5,
                    label=f"failed ({int(failed.sum())})")  # fmt: skip
            ax.plot(tried[failed], np.full(int(failed.sum()), 2 * ymin), "|", color="tab:red", markersize=8)
        ax.set_ylim(bottom=3 * ymin)
    ax.set_xlabel("log10 AVF score f(x, θ)")
    ax.set_ylabel("density")
    ax.set_title(f"AVF scores over P_X ({result.inputs.env_id})")
    ax.legend(loc="upper left", fontsize="small")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def write_plots(result: Evaluation) -> list[str]:
    """Write every plot that applies into ``result.out_dir``; returns their paths."""
    written = [
        plot_estimates(result, result.out_dir / "estimate.png"),
        plot_avf_scores(result, result.out_dir / "avf_scores.png"),
    ]
    return [p for p in written if p is not None]
