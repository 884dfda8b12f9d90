"""Where p comes from: the estimate of p split over the components of P_X's mixture.

Every domain's P_X is a mixture the wrapper names (``sample_components``: CartPole's and the
humanoid's ``nominal`` and ``hard`` boxes, highway's ``benign`` scenes and its ``cut_in``,
``boxed_in`` and ``tailgater`` generators), and ``component_of(x)`` tells which one drew an x. For a
component c, C_c = C · 1[x from c] is the failure indicator of the event "a failure from c", so the
estimator that estimated p, run on the same episodes with C_c in place of C, estimates
p_c = P(C = 1, x from c), with the same kind of interval and certified bound — unbiased as p̂ is,
and the p_c add up to p̂ exactly. Divided by the component's share π_c of P_X (from
:data:`SHARE_SAMPLES` draws of ``sample_components``), it is the failure rate within c, p_c / π_c.

:func:`component_table` does this on arrays; :func:`evaluation_components` for each estimate of an
:class:`~advgym.evaluation.result.Evaluation`; :mod:`advgym.report.writer` writes the result to
``report.json["p_by_component"]``, ``report.md`` and the printed summary.

Example:
    >>> import numpy as np
    >>> from advgym.report.components import component_table
    >>> labels = np.array(["nominal"] * 90 + ["hard"] * 10, dtype=object)
    >>> failure = np.arange(100) >= 95  # five failures, all from "hard"
    >>> rows = component_table(labels, failure, {"nominal": 0.9, "hard": 0.1})
    >>> [(r["component"], r["episodes"], r["failures"], r["p"]) for r in rows]
    [('nominal', 90, 0, 0.0), ('hard', 10, 5, 0.05)]

"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from advgym.estimation import Plan, vmc_estimate
from advgym.wrappers.base import InitialConditionWrapper

if TYPE_CHECKING:
    from advgym.evaluation.result import Evaluation

__all__ = ["component_lines", "component_shares", "component_table", "components_of", "evaluation_components"]

SHARE_SAMPLES = 100_000
"""Draws of ``sample_components`` that give each component's share π_c of P_X (standard error ≤ 0.0016)."""
_SHARE_STREAM = 71  # np.random.default_rng([seed, _SHARE_STREAM])


def component_shares(wrapper: Any, seed: int = 0, n: int = SHARE_SAMPLES) -> dict[str, float]:
    """Each component's share of P_X, from ``n`` draws of ``wrapper.sample_components``, largest first.

    A P_X that is not a mixture (the wrapper keeps the base ``sample_components``) is one component,
    ``"P_X"``, of share 1, and a wrapper with a ``component_shares()`` method gives its mixture
    weights exactly: no draws then (a draw can cost an env reset, as on the stock highway envs).
    """
    if type(wrapper).sample_components is InitialConditionWrapper.sample_components:
        return {"P_X": 1.0}
    exact = getattr(wrapper, "component_shares", None)
    if callable(exact):  # a wrapper that knows its mixture weights (the stock-env domains)
        shares = {str(k): float(v) for k, v in exact().items() if v > 0}
        return dict(sorted(shares.items(), key=lambda kv: -kv[1]))
    _, kinds = wrapper.sample_components(n, np.random.default_rng([seed, _SHARE_STREAM]))
    names, counts = np.unique(np.asarray(kinds, dtype=str), return_counts=True)
    order = np.argsort(-counts, kind="stable")
    return {str(names[i]): float(counts[i] / n) for i in order}


def component_table(
    labels: np.ndarray,
    failure: np.ndarray,
    shares: dict[str, float],
    plan: Plan | None = None,
    confidence: float = 0.95,
) -> list[dict[str, Any]]:
    """Per component: episodes, failures, p_c with its interval, the rate p_c / π_c and the share of p̂.

    Args:
        labels: The component of each episode's x (``component_of``), in episode order.
        failure: C of each episode.
        shares: π_c of every component (:func:`component_shares`); components seen only in
            ``labels`` get share None.
        plan: The AVF estimator's plan the episodes ran (its first ``len(failure)`` proposals), or the
            adaptive estimator's stages, for importance sampling; None: the episodes are VMC's (x ~ P_X).
        confidence: Interval level.

    """
    labels = np.asarray(labels, dtype=str)
    c = np.asarray(failure, dtype=bool).reshape(-1)
    if labels.shape != c.shape:
        raise ValueError(f"labels and failure must have one shape, got {labels.shape} and {c.shape}")
    if len(c) == 0:
        return []

    def estimate(flags: np.ndarray) -> Any:
        return plan.estimate(flags, confidence) if plan is not None else vmc_estimate(flags, confidence)

    total = estimate(c).p
    names = list(shares) + sorted(set(labels.tolist()) - set(shares))
    rows = []
    for name in names:
        member = labels == name
        est = estimate(c & member)
        share = shares.get(name)
        rate = None
        if share:
            rate = {"p": min(est.p / share, 1.0), "ci_low": min(est.ci_low / share, 1.0),
                    "ci_high": min(est.ci_high / share, 1.0)}  # fmt: skip
        rows.append({"component": name, "share_of_P_X": share, "episodes": int(member.sum()),
                     "failures": int((c & member).sum()), "p": est.p, "ci_low": est.ci_low, "ci_high": est.ci_high,
                     "certified_high": est.certified_high, "share_of_p": est.p / total if total > 0 else None,
                     "rate": rate})  # fmt: skip
    return rows


def evaluation_components(result: Evaluation, wrapper: Any) -> dict[str, list[dict[str, Any]]]:
    """:func:`component_table` for each estimate of ``result`` (``report.json["p_by_component"]``)."""
    tables: dict[str, list[dict[str, Any]]] = {}
    shares: dict[str, float] | None = None
    for name, est in result.estimates.items():
        outcomes = result.records.get(f"estimate/{name}", [])
        if not outcomes:
            continue
        if shares is None:
            shares = component_shares(wrapper, int(result.settings["seed"]))
        x = np.stack([np.asarray(o.initial_condition, dtype=np.float64) for o in outcomes])
        c = np.array([o.failure for o in outcomes], dtype=bool)
        tables[name] = component_table(wrapper.component_of(x), c, shares, result.plans.get(name), est.confidence)
    return tables


def components_of(result: Evaluation) -> dict[str, list[dict[str, Any]]]:
    """:func:`evaluation_components` of ``result``, computed once and kept on it (empty without its wrapper)."""
    if result.p_by_component is None:
        result.p_by_component = {} if result.wrapper is None else evaluation_components(result, result.wrapper)
    return result.p_by_component  # type: ignore[no-any-return]


def component_lines(tables: dict[str, list[dict[str, Any]]], markdown: bool) -> list[str]:
    """The "Where p comes from" section of ``report.md`` (``markdown``) or of the printed summary."""
    if not tables:
        return []
    lines = (
        ["", "## Where p comes from: P_X components", ""] if markdown else ["", "Where p comes from (P_X components):"]
    )
    header = ["estimator", "component", "share of P_X", "episodes", "failures", "p_c", "95% CI", "share of p",
              "rate p_c/π_c"]  # fmt: skip
    rows = []
    for estimator, table in tables.items():
        for r in table:
            share = "" if r["share_of_P_X"] is None else f"{r['share_of_P_X']:.3g}"
            of_p = "" if r["share_of_p"] is None else f"{r['share_of_p']:.0%}"
            rate = (
                ""
                if r["rate"] is None
                else f"{r['rate']['p']:.3g} [{r['rate']['ci_low']:.3g}, {r['rate']['ci_high']:.3g}]"
            )
            rows.append([estimator, r["component"], share, str(r["episodes"]), str(r["failures"]), f"{r['p']:.3g}",
                         f"[{r['ci_low']:.3g}, {r['ci_high']:.3g}]", of_p, rate])  # fmt: skip
    if markdown:
        lines += ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
    else:
        widths = [max(len(v) for v in col) for col in zip(header, *rows, strict=True)]
        lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip() for r in [header, *rows]]
    bullet = "- " if markdown else "  "
    lines.append(f"{bullet}p_c = P(failure, x from c), estimated by the same estimator on the same episodes with "
                 "only c's failures counted (the p_c add up to p); π_c from "
                 f"{SHARE_SAMPLES} draws of P_X; episodes: how many of the estimate's x came from c")  # fmt: skip
    return lines
