"""What kinds of failure there are: the failures an evaluation met, grouped into modes.

A user who has found failures next asks what kinds there are, how much of p each carries and what
each looks like. :func:`find_failure_modes` answers on arrays: it standardises the failing x to the
unit box of ``initial_condition_space`` (every component weighs by its range, whatever its unit),
fits Gaussian mixtures with diagonal covariances (scikit-learn's ``GaussianMixture``) for k = 1 …
:data:`MAX_MODES` components and keeps the k of the smallest BIC (Schwarz 1978), so the number of
modes comes from the data, one mode included. Each mode reports

* its failures and, with importance weights (the estimate's w = p_X / q, 1 for VMC), its share of
  the estimated p: Σ_mode w C / Σ w C, the part of p̂ its failures carry;
* the components of x that set it apart, with the range its failures span (5th–95th percentile) in
  the domain's names and units: those whose distribution in the mode differs from P_X's by a
  Kolmogorov–Smirnov distance of at least :data:`MIN_SEPARATION`, significant at 5 % after a
  Bonferroni correction over the components. First what sets the mode apart from the other x of its
  own P_X component (e.g. all ``cut_in`` scenes), when its failures came mostly from one, then from
  P_X as a whole (what makes a ``cut_in`` scene); without P_X draws, from the other modes;
* the P_X component its failures came from (``component_of``, e.g. highway's ``cut_in``);
* a representative: the failure nearest the mode's mean among those of its component (the one the
  mode is labelled with), which replays as a failure.

:func:`evaluation_failure_modes` collects the failures of an :class:`~advgym.evaluation.result.Evaluation`
(search and estimation phases, with the reported estimate's weights) and adds each representative's
``advgym-replay`` command; :mod:`advgym.report.writer` writes the result to ``report.json["failure_modes"]``.

Example:
    >>> import numpy as np
    >>> from gymnasium import spaces
    >>> from advgym.report.failure_modes import find_failure_modes
    >>> rng = np.random.default_rng(0)
    >>> x = np.concatenate([rng.normal(0.2, 0.01, (30, 2)), rng.normal(0.8, 0.01, (30, 2))])
    >>> result = find_failure_modes(x, spaces.Box(0.0, 1.0, shape=(2,)), names=("a", "b"))
    >>> len(result.modes), [m.failures for m in result.modes]
    (2, [30, 30])

"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from advgym.engine.replay import replay_command
from advgym.report.html import code_block, plural

if TYPE_CHECKING:
    from advgym.evaluation.result import Evaluation

__all__ = [
    "FailureMode",
    "FailureModes",
    "Representative",
    "evaluation_failure_modes",
    "failure_modes_of",
    "find_failure_modes",
    "mode_lines",
]

MAX_MODES = 8
"""The most modes considered."""
MIN_FAILURES_PER_MODE = 5
"""k is tried only up to (distinct failures) / 5: a mode of fewer failures says little about its region."""
REG_COVAR = 1e-3
"""Variance floor of every mixture component, in the unit box (a standard deviation ≥ 3 % of the range):
failures at one x, or a discrete component such as a lane, do not make a mode of their own."""
MAX_FEATURES = 4
"""At most this many components describe a mode."""
MIN_SEPARATION = 0.4
"""A component describes a mode only if its Kolmogorov–Smirnov distance is at least this (and significant)."""
REFERENCE_SAMPLES = 16384
"""P_X draws the modes are compared with."""
COSTLY_DRAW_SAMPLES = 2000
"""The P_X draws of each report figure where a draw runs the env's reset (``costly_draws``: the stock highway
envs), in place of :data:`REFERENCE_SAMPLES` and the score histogram's 20,000: 36,000 draws would cost about 6 min
on ``highway-fast-v0`` and an hour on ``intersection-v0``, more than the evaluation itself."""


def report_draws(wrapper: Any, samples: int) -> int:
    """The P_X draws a report figure makes: ``samples``, or :data:`COSTLY_DRAW_SAMPLES` where draws are costly."""
    return min(samples, COSTLY_DRAW_SAMPLES) if getattr(wrapper, "costly_draws", False) else samples


MIN_REFERENCE = 100
"""A mode is compared with its component's draws only when there are at least this many."""
_REFERENCE_STREAM = 61  # the P_X draws: np.random.default_rng([seed, _REFERENCE_STREAM])
RULE = (
    f"k = 1 … min({MAX_MODES}, failures / {MIN_FAILURES_PER_MODE}) diagonal Gaussian mixtures on x scaled to the "
    "unit box of initial_condition_space; the k of the smallest BIC"
)


@dataclass
class Representative:
    """One failing episode of a mode: (x, seed) replays it."""

    initial_condition: np.ndarray
    seed: int
    policy: str | None = None
    """The policy file that failed (None on arrays)."""
    replay: str | None = None
    """The ``advgym-replay`` command that re-runs it (None on arrays)."""
    index: int = 0
    """Its row in the failures given to :func:`find_failure_modes`."""

    def to_dict(self, names: Sequence[str]) -> dict[str, Any]:
        x = {name: float(v) for name, v in zip(names, self.initial_condition, strict=True)}
        return {"initial_condition": x, "seed": int(self.seed), "replay": self.replay, "policy": self.policy}


@dataclass
class FailureMode:
    """One mode: its failures, its share of p, what sets it apart and a representative."""

    mode: int
    """1, 2, … in decreasing share of p (else of failures)."""
    failures: int
    share_of_p: float | None
    """Σ w over its failures / Σ w over all (None without weights)."""
    features: list[dict[str, Any]]
    """Components that set it apart: ``name``, ``unit``, ``low``, ``high`` (its failures' 5–95 %),
    ``p_x_low``, ``p_x_high`` (P_X's), ``separation`` (Kolmogorov–Smirnov distance) and ``text``."""
    representative: Representative
    component: str | None = None
    """The P_X component most of its failures came from."""
    component_share: float | None = None
    """The share of its failures from that component."""
    members: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """Rows of the failures given that belong to it."""

    def description(self) -> str:
        """One line, e.g. ``cut_in: car2:speed 11–17 m/s, car1:gap 16–20 m`` (no prefix for a P_X of one component)."""
        parts = ", ".join(f["text"] for f in self.features) or "no component sets it apart"
        return f"{self.component}: {parts}" if self.component and self.component != "P_X" else parts

    def to_dict(self, names: Sequence[str]) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "failures": self.failures,
            "share_of_p": self.share_of_p,
            "component": self.component,
            "component_share": self.component_share,
            "description": self.description(),
            "features": self.features,
            "representative": self.representative.to_dict(names),
        }


@dataclass
class FailureModes:
    """The modes and how their number was chosen."""

    modes: list[FailureMode]
    names: tuple[str, ...]
    rule: str = RULE
    bic: dict[int, float] = field(default_factory=dict)
    """BIC of each k tried."""
    distinct_failures: int = 0
    sources: dict[str, int] = field(default_factory=dict)
    """The failures clustered, by the stage of the evaluation that met them ("search", "estimate")."""

    def method(self) -> dict[str, Any]:
        """JSON-able: the rule, the BIC of each k and the failures clustered (with the stages they came from)."""
        return {"rule": self.rule, "bic": {str(k): v for k, v in self.bic.items()},
                "distinct_failures": self.distinct_failures, "modes": len(self.modes),
                "sources": dict(self.sources)}  # fmt: skip


def _fmt(v: float) -> str:
    return f"{v:.3g}"


def _feature_text(name: str, unit: str, low: float, high: float) -> str:
    span = _fmt(low) if _fmt(low) == _fmt(high) else f"{_fmt(low)}–{_fmt(high)}"
    return f"{name} {span}{f' {unit}' if unit else ''}"


def _ks(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two-sample Kolmogorov–Smirnov distance and its p-value (scipy's ``ks_2samp``) per column of a and b."""
    from scipy import stats

    d, p = np.zeros(a.shape[1]), np.ones(a.shape[1])
    for j in range(a.shape[1]):
        test = stats.ks_2samp(a[:, j], b[:, j], method="asymp")
        d[j], p[j] = float(test.statistic), float(test.pvalue)
    return d, p


def _features(
    x: np.ndarray,
    inside: np.ndarray,
    groups: list[tuple[np.ndarray, np.ndarray | None, str]],
    names: tuple[str, ...],
    units: tuple[str, ...],
    constant: np.ndarray,
) -> list[dict[str, Any]]:
    """The components that set a mode apart, from the first comparison in ``groups`` on.

    ``x`` the mode's failures (domain units), ``inside`` its distinct rows scaled to the unit box;
    each group is (rows to compare with, scaled; the same in domain units or None; what they are).
    A component qualifies when its Kolmogorov–Smirnov distance is at least :data:`MIN_SEPARATION`
    and significant at 5 % family-wise (Bonferroni over the d components).
    """
    features: list[dict[str, Any]] = []
    used: set[int] = set()
    for scaled, raw, compared_with in groups:
        separation, p_value = _ks(inside, scaled)
        for c in np.argsort(-separation):
            if len(features) == MAX_FEATURES or separation[c] < MIN_SEPARATION:
                break
            if c in used or constant[c] or p_value[c] >= 0.05 / len(names):
                continue
            used.add(int(c))
            lo, hi = np.percentile(x[:, c], [5, 95])
            ref_lo, ref_hi = (None, None) if raw is None else np.percentile(raw[:, c], [5, 95])
            features.append({"name": names[c], "unit": units[c], "low": float(lo), "high": float(hi),
                             "p_x_low": None if ref_lo is None else float(ref_lo),
                             "p_x_high": None if ref_hi is None else float(ref_hi),
                             "compared_with": compared_with, "separation": float(separation[c]),
                             "text": _feature_text(names[c], units[c], lo, hi)})  # fmt: skip
    return features


def _cluster(u: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray, dict[int, float]]:
    """Labels, the means and the BIC per k of the BIC-best diagonal Gaussian mixture of the rows of u."""
    from sklearn.mixture import GaussianMixture  # imported late: scikit-learn is slow to import

    n = len(u)
    ks = range(1, max(1, min(MAX_MODES, n // MIN_FAILURES_PER_MODE)) + 1)
    best, bic = None, {}
    for k in ks:
        gmm = GaussianMixture(k, covariance_type="diag", reg_covar=REG_COVAR, n_init=3, random_state=seed)
        gmm.fit(u)
        bic[k] = float(gmm.bic(u))
        if best is None or bic[k] < bic[best[0]]:
            best = (k, gmm)
    assert best is not None
    gmm = best[1]
    labels = gmm.predict(u)
    return labels, np.asarray(gmm.means_), bic


def find_failure_modes(
    x: np.ndarray,
    space: Any,
    *,
    names: Sequence[str],
    units: Sequence[str] = (),
    weights: np.ndarray | None = None,
    reference: np.ndarray | None = None,
    components: np.ndarray | None = None,
    reference_components: np.ndarray | None = None,
    seeds: np.ndarray | None = None,
    seed: int = 0,
) -> FailureModes:
    """Group the failing initial conditions ``x`` (n, d) into modes (see the module docstring).

    Args:
        x: The failing x, one row per failure; equal rows are clustered once (their weights add).
        space: ``initial_condition_space`` (a Box): its bounds scale every component to [0, 1].
        names: The components' names.
        units: Their units (empty: none stated).
        weights: Each failure's importance weight in the estimate of p (0 for one met only in a
            search); None: no share of p.
        reference: Draws from P_X the modes are compared with (None: compared with each other).
        components: The P_X component of each failure (``component_of``), or None.
        reference_components: The component of each ``reference`` draw: a mode whose failures came
            mostly from component c is then compared with P_X's draws from c (at least
            :data:`MIN_REFERENCE` of them), i.e. with what that generator usually makes, so its
            features say what its failing x have that c's x in general do not.
        seeds: Each failure's episode seed, for its representative (default 0).
        seed: Fixes the mixture fits.

    """
    x = np.asarray(x, dtype=np.float64)
    low, high = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
    names = tuple(names)
    if x.ndim != 2 or x.shape[1] != len(names) or low.shape != (len(names),):
        raise ValueError(f"x must have shape (n, {len(names)}) to match names and the space, got {x.shape}")
    if not np.all(np.isfinite(low) & np.isfinite(high)):
        raise ValueError("the initial-condition space must have finite bounds to scale x by")
    units = tuple(units) if len(units) == len(names) else ("",) * len(names)
    w = None if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if w is not None and (w.shape != (len(x),) or np.any(w < 0)):
        raise ValueError(f"weights must be {len(x)} non-negative numbers, got shape {w.shape}")
    if len(x) == 0:
        return FailureModes([], names)
    unique, first, inverse = np.unique(x, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    span = np.where(high > low, high - low, 1.0)
    u = (unique - low) / span
    labels_u, means, bic = _cluster(u, seed) if len(unique) > 1 else (np.zeros(1, int), u.copy(), {1: 0.0})
    labels = labels_u[inverse]
    ref_u = None if reference is None else (np.asarray(reference, dtype=np.float64) - low) / span
    total_w = None if w is None else float(w.sum())
    modes = []
    k = int(labels_u.max()) + 1
    for j in range(k):
        rows = np.flatnonzero(labels == j)
        if len(rows) == 0:
            continue
        inside = u[labels_u == j]
        component = share = None
        if components is not None:
            kinds, counts = np.unique(np.asarray(components, dtype=str)[rows], return_counts=True)
            component, share = str(kinds[np.argmax(counts)]), float(counts.max() / len(rows))
        groups: list[tuple[np.ndarray, np.ndarray | None, str]] = []
        if ref_u is not None and reference is not None:
            if component is not None and reference_components is not None:
                same = np.flatnonzero(np.asarray(reference_components, dtype=str) == component)
                if MIN_REFERENCE <= len(same) < len(reference):
                    groups.append((ref_u[same], np.asarray(reference)[same], f"P_X's {component} draws"))
            groups.append((ref_u, np.asarray(reference), "P_X"))
        elif k > 1:
            groups.append((u[labels_u != j], None, "the other modes"))
        features = _features(x[rows], inside, groups, names, units, high <= low)
        # The representative (the GIF the report shows) is a failure of the component the mode is labelled
        # with: the one of that component nearest the mode's mean, not a minority draw that happens to be nearer.
        candidates = np.flatnonzero(labels_u == j)
        if component is not None:
            labelled = candidates[np.asarray(components, dtype=str)[first[candidates]] == component]
            candidates = labelled if len(labelled) else candidates
        nearest = candidates[np.argmin(np.sum((u[candidates] - means[j]) ** 2, axis=1))]
        rep = int(first[nearest])
        share_of_p = None
        if w is not None and total_w:
            share_of_p = float(w[rows].sum() / total_w)
        modes.append(FailureMode(0, len(rows), share_of_p, features,
                                 Representative(x[rep].copy(), int(0 if seeds is None else seeds[rep]), index=rep),
                                 component, share, rows))  # fmt: skip
    modes.sort(key=lambda m: (-(m.share_of_p or 0.0), -m.failures))
    for number, mode in enumerate(modes, start=1):
        mode.mode = number
    return FailureModes(modes, names, bic=bic, distinct_failures=len(unique))


def _headline_estimate(result: Evaluation) -> str | None:
    """The name of the reported estimate: the AVF's (plain or adaptive), else the safeguard's VMC, else VMC's."""
    for name in ("avf", "avf-adaptive", "safeguard-vmc", "vmc"):
        if name in result.estimates:
            return name
    return None


def evaluation_failure_modes(result: Evaluation, wrapper: Any) -> FailureModes:
    """The failure modes of an evaluation: every failure of its search and estimation phases.

    ``wrapper`` is the env's :class:`~advgym.wrappers.InitialConditionWrapper` (its space, names,
    units, ``component_of`` and P_X). Failures of the reported estimate carry its importance
    weights (``Ẑ / h`` for the AVF estimator, 1 for VMC), all others weight 0, so ``share_of_p``
    splits the reported p̂. ``--mode select`` evaluations (several policies) have no modes.
    """
    headline = _headline_estimate(result)
    xs: list[np.ndarray] = []
    seeds: list[int] = []
    weights: list[float] = []
    seen: dict[tuple[bytes, int], int] = {}  # an episode met in two phases (x, seed) counts once
    sources: dict[str, int] = {}
    for phase, outcomes in result.records.items():
        if phase.startswith("select/"):
            continue
        plan = result.plans.get(phase.removeprefix("estimate/")) if phase.startswith("estimate/") else None
        plan_weights = None if plan is None else plan.weights
        for t, o in enumerate(outcomes):
            if not o.failure:
                continue
            weight = 0.0
            if headline is not None and phase == f"estimate/{headline}":
                weight = float(plan_weights[t]) if plan_weights is not None else 1.0
            x = np.asarray(o.initial_condition, dtype=np.float64)
            key = (x.tobytes(), int(o.seed))
            if key in seen:
                weights[seen[key]] += weight
                continue
            seen[key] = len(xs)
            stage = phase.split("/", 1)[0]
            sources[stage] = sources.get(stage, 0) + 1
            xs.append(x)
            seeds.append(int(o.seed))
            weights.append(weight)
    names = tuple(result.initial_condition_names)
    if not xs:
        return FailureModes([], names)
    x = np.stack(xs)
    reference_rng = np.random.default_rng([int(result.settings["seed"]), _REFERENCE_STREAM])
    reference, reference_components = wrapper.sample_components(report_draws(wrapper, REFERENCE_SAMPLES), reference_rng)
    modes = find_failure_modes(
        x, wrapper.initial_condition_space, names=names, units=getattr(wrapper, "initial_condition_units", ()),
        weights=np.array(weights) if headline is not None else None, reference=reference,
        reference_components=reference_components,
        components=wrapper.component_of(x), seeds=np.array(seeds), seed=int(result.settings["seed"]),
    )  # fmt: skip
    modes.sources = sources
    inputs, deterministic = result.inputs, bool(result.settings["deterministic"])
    for mode in modes.modes:
        rep = mode.representative
        rep.policy = str(Path(inputs.policy).resolve())
        rep.replay = replay_command(inputs.policy, inputs.env_id, inputs.env_config, rep.seed,
                                    rep.initial_condition, deterministic)  # fmt: skip
    return modes


def failure_modes_of(result: Evaluation) -> FailureModes | None:
    """:func:`evaluation_failure_modes` of ``result``, computed once and kept on it (None without its wrapper).

    What ``report.json["failure_modes"]``, ``report.md`` and the printed summary show; each mode's
    ``representative`` (x, seed, policy, replay command) is the episode to render.
    """
    if result.failure_modes is None and result.wrapper is not None:
        result.failure_modes = evaluation_failure_modes(result, result.wrapper)
    return result.failure_modes


_STAGES = {"search": "failure search", "estimate": "estimate", "select": "checkpoint ranking"}


def mode_lines(modes: FailureModes | None, markdown: bool) -> list[str]:
    """The "Failure modes" section of ``report.md`` (``markdown``) or of the printed summary."""
    if modes is None or not modes.modes:
        return []
    lines = ["", "## Failure modes", ""] if markdown else ["", "Failure modes:"]
    bullet = "- " if markdown else "  "
    for m in modes.modes:
        share = "" if m.share_of_p is None else f", {m.share_of_p:.0%} of p"
        origin = "" if m.component in (None, "P_X") else f" ({m.component_share:.0%} from {m.component})"
        lines.append(f"{bullet}mode {m.mode}: {plural(m.failures, 'failure')}{share}{origin} — {m.description()}")
        if not markdown:
            lines.append(f"    replay: {m.representative.replay}")
    estimated = any(m.share_of_p is not None for m in modes.modes)
    if estimated and set(modes.sources) - {"estimate"}:  # the search's failures: in the modes, not in the estimate
        met = " and ".join(f"{n} in the {_STAGES.get(stage, stage)}" for stage, n in modes.sources.items())
        lines.append(f"{bullet}the modes group every failure met ({met}); p and its shares come from the "
                     "estimate's failures alone, so a mode can count more failures than the estimate")  # fmt: skip
    lines.append(f"{bullet}{plural(len(modes.modes), 'mode')} of {modes.distinct_failures} distinct failing x: "
                 f"{modes.rule}; a mode is described by the components whose distribution in it differs from that "
                 "of the rest of its P_X component, then of P_X (Kolmogorov–Smirnov ≥ 0.4, significant at 5 % with "
                 "Bonferroni), with its failures' 5–95 % range")  # fmt: skip
    if markdown:  # the replay commands (dozens of numbers each) folded away, one block per mode
        lines += ["", "<details>", "<summary>The command that replays each mode's representative failure</summary>"]
        for m in modes.modes:
            lines += ["", f"mode {m.mode}:", "", *code_block(m.representative.replay)]
        lines += ["", "</details>"]
    return lines
