"""The AVF quality gate: whether the fitted AVF predicts failures better than knowing nothing about x.

An AVF steers the search and the estimator's proposal; one that learnt nothing still gives
unbiased estimates (the estimator's floor sees to that) but can cost up to ≈ (1 + 1/floor) × VMC's
variance, and its search is a random one. :func:`avf_quality` judges the fit on its held-out part
(:class:`~advgym.avf.model.FitReport`) by two tests, either of which fails the gate:

* **log-loss**: the AVF's held-out log-loss is no lower than the constant predictor's (the
  training failure rate for every episode): it predicts worse than ignoring x and θ;
* **AUC**: the held-out AUC is within ``min(max(0.05, 2 σ₀), 0.25)`` of 0.5, σ₀ = √((n₁ + n₀ + 1) /
  (12 n₁ n₀)) being the standard deviation of the AUC (the Mann–Whitney statistic over n₁ n₀) of an
  AVF that ranks at random (Hanley & McNeil 1982; Mann & Whitney 1947): its ranking is
  indistinguishable from chance. The margin is capped at 0.25 so that a tiny held-out part (one
  success among 15 failures gives 2 σ₀ = 0.61) does not fail an AVF that ranks it perfectly: an AUC
  above 0.75 counts as a ranking. A held-out part without failures cannot show one, and fails.

An evaluation whose AVF fails the gate says so and says what its risk estimation does about it
(:data:`POOR_AVF_ESTIMATION`): the plain fixed-budget estimate spends every episode on VMC instead and
reports VMC's Clopper-Pearson interval (docs/statistics.md, "Never worse than plain Monte Carlo"); the
adaptive estimator and the anytime-valid targets
(``precision``, ``certify_below``) run without one, their bounds holding for any AVF. An AVF
without a fit report (a given callable) is ``"unchecked"`` and used as is.

Example:
    >>> from advgym.avf.quality import avf_quality
    >>> from advgym.avf.model import FitReport
    >>> fit = FitReport("mlp", 900, 100, 60, 7, 0.31, 0.25, 0.52, 0.07, 500, 250, True, 1.0)
    >>> q = avf_quality(fit)
    >>> q["decision"], q["protect"]
    ('poor', True)

"""

from __future__ import annotations

import math
from typing import Any

MIN_AUC_MARGIN, MAX_AUC_MARGIN = 0.05, 0.25
"""The AUC must exceed 0.5 by 2 σ₀, but by at least the first and at most the second of these, to pass."""
POOR_AVF_ESTIMATION = {
    "safeguard": "it is not used to weight episodes: every estimation episode runs as plain Monte Carlo, whose "
    "Clopper-Pearson interval is reported",
    "adaptive": "the adaptive estimator has no safeguard: its estimate stays unbiased and certified_high holds for any "
    "AVF, but a poor AVF can make it noisier than VMC; --estimator avf spends half the episodes on VMC instead",
    "peer": "the peer methods (cem, ams) do not weight by the AVF (cem-avf only starts from it), so their estimate "
    "stays unbiased; a poor AVF only makes cem-avf's first stage less useful",
    "anytime": "the anytime-valid estimate runs without a safeguard, which its bounds do not need (they hold for any "
    "AVF), but it may take longer than VMC's to reach the target",
}
"""What the risk estimation does with an AVF that fails the gate, by how it runs: the plain fixed-budget AVF
estimator (``"safeguard"``), the adaptive estimator, or the anytime-valid one run to a target."""


def chance_auc_sd(n_failures: int, n_successes: int) -> float:
    """Standard deviation of the AUC of a random ranking of n₁ failures and n₀ successes (no ties)."""
    if n_failures < 1 or n_successes < 1:
        return math.inf
    return math.sqrt((n_failures + n_successes + 1) / (12.0 * n_failures * n_successes))


def avf_quality(fit_report: Any, estimation: str | None = "safeguard") -> dict[str, Any]:
    """Judge an AVF by its held-out fit (a :class:`~advgym.avf.model.FitReport`, or None); JSON-able.

    Args:
        fit_report: The AVF's fit report; None for an AVF without one.
        estimation: How the risk estimation runs, for the message of an AVF that fails: a key of
            :data:`POOR_AVF_ESTIMATION`, or None when no estimate is made (a search alone).

    Returns:
        ``{"decision": "ok" | "poor" | "unchecked", "protect": bool, "reasons": [...],
        "message": one plain sentence, and the numbers: held_out_log_loss, constant_log_loss,
        held_out_auc, auc_threshold, held_out_failures, held_out_episodes}``.

    """
    if estimation is not None and estimation not in POOR_AVF_ESTIMATION:
        raise ValueError(f"unknown estimation {estimation!r}; use one of {', '.join(POOR_AVF_ESTIMATION)} or None")
    if fit_report is None:
        return {"decision": "unchecked", "protect": False, "reasons": [],
                "message": "AVF quality: not checked (the AVF has no fit report); it is used as given"}  # fmt: skip
    n_held, n_fail = int(fit_report.n_held_out), int(fit_report.held_out_failures)
    threshold = 0.5 + min(max(MIN_AUC_MARGIN, 2.0 * chance_auc_sd(n_fail, n_held - n_fail)), MAX_AUC_MARGIN)
    loss, constant, auc = float(fit_report.held_out_log_loss), float(fit_report.base_rate_log_loss), None
    reasons = []
    if loss >= constant:
        reasons.append(f"its held-out log-loss {loss:.3g} is no better than the constant predictor's {constant:.3g}")
    if fit_report.held_out_auc is None:
        reasons.append(f"its held-out part ({n_held} episodes) has no failures, so its ranking cannot be checked")
    else:
        auc = float(fit_report.held_out_auc)
        if auc <= threshold:
            reasons.append(f"its held-out AUC {auc:.3f} is not clearly above chance (0.5; needs > {threshold:.3f})")
    numbers = {"held_out_log_loss": loss, "constant_log_loss": constant, "held_out_auc": auc,
               "auc_threshold": threshold, "held_out_failures": n_fail, "held_out_episodes": n_held}  # fmt: skip
    if not reasons:
        message = (f"AVF quality: ok (held-out AUC {auc:.3f} > {threshold:.3f}, "
                   f"log-loss {loss:.3g} below the constant predictor's {constant:.3g})")  # fmt: skip
        return {"decision": "ok", "protect": False, "reasons": [], "message": message, **numbers}
    consequence = "" if estimation is None else f" and {POOR_AVF_ESTIMATION[estimation]}"
    message = (
        "AVF quality: POOR — the AVF has learnt little about where this agent fails: " + "; ".join(reasons) + ". "
        f"Its search is close to random{consequence}"
    )
    return {"decision": "poor", "protect": True, "reasons": reasons, "message": message, **numbers}
