"""The AVF estimator with proposals that use P_X's components and the evaluation's own first episodes.

:class:`AdaptiveAVFEstimator` estimates p = E_{P_X}[C] as :class:`~advgym.estimation.importance.AVFEstimator`
does (importance sampling with q ∝ max(f^α, ε) P_X, drawn by rejection), with three changes, each
an option and each unbiased for any AVF:

* **Stratification** (``stratify``): P_X is a mixture of named components (the wrapper's
  ``sample_components``: CartPole's nominal and hard boxes, highway's scene generators). p = Σ_c p_c
  with p_c = E_{P_X}[C 1_c], and each p_c is estimated by importance sampling *inside* component c
  (q_c ∝ h_c 1_c P_X, weights Ẑ_c / h_c with Ẑ_c the mean of h_c 1_c over fresh P_X draws), from
  n_c episodes. The allocation is Neyman's (Cochran 1977, §5.5) as if the AVF's mean rate r_c in
  each component were right and the episodes inside it VMC: n_c ∝ π_c √r_c, with at least
  ``min_share`` of a stage in every component. It uses f only through its component means (the
  best-calibrated thing an AVF has), never its within-component shape, which the importance
  sampling inside the component uses instead.
* **Adaptive stages** (``stages``): the episodes run in stages of sizes fixed in advance; the
  proposal of stage k is fixed from the pilot and the outcomes of stages < k: each component's rate
  is recalibrated, r_c = κ_c · mean_c(f) with κ_c = (failures seen in c + 1) / (Σ f over the
  episodes run in c + 1) (one pseudo-failure each side, so κ = 1 until the episodes say more), and,
  with ``alpha="pilot"``, the exponent too (below). Stage k's estimate p̂_k uses its own episodes,
  its own fixed proposal and its own normaliser draws, so E[p̂_k | stages < k] = p, and the stages
  are combined with weights λ_k = n_k / T fixed before any episode: E[Σ λ_k p̂_k] = p exactly
  (the stages are martingale differences; Owen 2013, *Monte Carlo theory, methods and examples*,
  §10.5, for adaptive importance sampling). Weighting the stages by their estimated variances
  instead would be data-dependent and biased; we do not.
* **α chosen before the episodes it weights** (``alpha="pilot"``): stage 1 uses α = ½ (Prop. 3.2
  of the paper); from stage 2 on, each component whose earlier episodes saw at least
  ``alpha_min_failures`` failures takes the α of :data:`ALPHA_CANDIDATES` with the smallest
  estimated second moment Ẑ_α · E_{P_X}[C 1_c / h_α], estimated from those episodes by
  reweighting them (their own weights Ẑ / h times 1 / h_α). It recalibrates how sharp f is, where
  κ_c recalibrates its level.

Every component's proposal has the same floor ε = ``floor`` · E_{P_X}[f^α] (over the whole pilot,
as the plain estimator's) and its own cap. A floor relative to each component's own mean would sit
high in a component where the AVF is high: on CartPole's final agent it put ~90 % of the hard
component's mass below the floor, where only the AVF's calibration trend speaks for the failure
rate, and the headline interval took the trend's wide limit over that mass: tens of times p wide.
The shared floor is as accurate and its interval is compared with the plain estimator's at the same
T by ``benchmarks/interval_width.py --adaptive``.

The headline interval rests, as the plain estimator's does, on the AVF covering the failure
regions (:data:`ADAPTIVE_INTERVAL_ASSUMPTION`); ``certified_high`` assumes nothing (a union bound
over the stage × component cells).

The cells. The estimator runs its episodes in *cells*, one per component c of P_X in each stage k. A
:class:`Cell` holds its fixed proposal h_kc (its exponent α and floor), its n_kc episodes, drawn by
rejection from q_kc ∝ h_kc 1_c P_X (:func:`sample_cell`), and its own normaliser Ẑ_kc, the mean of
h_kc 1_c over fresh P_X draws (:func:`cell_normalizers`); a :class:`Stage` holds its cells and its
weight λ_k = n_k / T. :func:`allocate` splits a stage's episodes over its cells, and :func:`combine`
turns cells with outcomes into the estimate p̂ = Σ_k λ_k Σ_c Ẑ_kc mean(C / h) and its intervals.

The headline interval is the Fay–Feuer gamma interval (:func:`~advgym.estimation.intervals.gamma_interval`)
of the weighted sum, with variance Σ_k λ_k² Σ_c Var(p̂_kc) and the "one more failure" of the
heaviest cell: in a cell with failures, the rule of the plain estimator
(:func:`~advgym.estimation.intervals.unseen_failure_weight`); in a cell without, the same assumption — an
unseen failure weighs at most :data:`~advgym.estimation.intervals.TAIL_FACTOR` (5) times the heaviest failure
seen in any cell, as a share of p̂, and no more than the cell's heaviest episode; with no failure
anywhere, the largest possible weight. It rests on the AVF covering the failure regions, as the
plain estimator's does. (Fay and Feuer's own rule for strata, the largest weight of any stratum,
with or without events, made it 35× p wide on CartPole's final agent, where the nominal component
never fails.) ``certified_high`` assumes nothing: a union bound over
the cells, each with :func:`~advgym.estimation.intervals.certified_upper_bound` (the floor bounds every
weight in its own cell) at δ n_kc / T, summed over components, the smallest over stages.
:data:`ADAPTIVE_INTERVAL_ASSUMPTION` says this in one line (``Estimate.assumption``).

A run's stages are its :class:`StagedPlan`, the counterpart of the plain estimator's
:class:`~advgym.estimation.proposal.ProposalPlan` (which, unlike it, exists only after the run: stage k's
proposal waits for stage k - 1's outcomes): it re-estimates p from other outcomes of the same
episodes (the P_X component table), gives each episode's weight (the failure modes' shares) and the
estimate after each whole stage (the running curve; a prefix inside a stage is no estimate).

Unbiased when every component of P_X appears in the pilot (a component of mass π goes unseen with
probability (1 - π)^pilot_samples); a component that the normaliser draws meet but the pilot did
not is an error, not a silent bias.

Example:
    >>> import numpy as np
    >>> from advgym.estimation import AdaptiveAVFEstimator, Seam
    >>> def sample_components(n, rng):  # P_X: uniform on [0, 1]; two components by the draw
    ...     x = rng.random((n, 1))
    ...     return x, np.where(x[:, 0] < 0.9, "safe", "risky").astype(object)
    >>> evaluate = lambda xs, seeds: (xs[:, 0] > 0.99) & (seeds % 2 == 0)  # p = 0.005
    >>> seam = Seam(None, evaluate, score=lambda xs: np.clip(xs[:, 0] - 0.9, 0.001, 1.0),
    ...             sample_components=sample_components)
    >>> est = AdaptiveAVFEstimator(None).run(seam, episodes=400, seed=0).estimate
    >>> est.method, est.episodes, bool(est.ci_low < 0.005 < est.ci_high)
    ('avf-adaptive', 400, True)

"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from advgym.engine.episode import episode_seeds
from advgym.engine.sampling import (
    AVFLike,
    ComponentSampler,
    Sampler,
    Scorer,
    check_run_args,
    checked_probabilities,
    run_episodes,
)
from advgym.estimation.base import Estimate, EstimationError, EstimationRecord, Estimator, Seam, WeightDetails
from advgym.estimation.importance import AVFEstimator
from advgym.estimation.intervals import (
    TAIL_FACTOR,
    certified_upper_bound,
    check_confidence,
    failure_weight_warnings,
    gamma_interval,
    unseen_failure_weight,
)
from advgym.estimation.proposal import Proposal, check_alpha
from advgym.wrappers.base import InitialConditionWrapper

__all__ = [
    "ADAPTIVE_INTERVAL_ASSUMPTION",
    "ALPHA_CANDIDATES",
    "METHOD",
    "AdaptiveAVFEstimator",
    "Cell",
    "Stage",
    "StagedPlan",
    "allocate",
    "combine",
    "has_components",
]

METHOD = "avf-adaptive"
"""The name a stratified, staged estimate goes by (``Estimate.method``, ``AdaptiveAVFEstimator.name``)."""
ADAPTIVE_INTERVAL_ASSUMPTION = (
    "assumes the AVF covers the failure regions (an unseen failure weighs at most 5x the heaviest seen: in a stage "
    "and component without failures, the heaviest seen in any, and no more than that cell's heaviest episode; below "
    "the AVF's floor failures follow its calibration trend); certified_high assumes nothing (a union bound over the "
    "stage x component cells)"
)
"""What the adaptive estimator's headline interval rests on (``Estimate.assumption``; the module docstring says why)."""


@dataclass
class Cell:
    """One component in one stage: its fixed proposal, its normaliser, its episodes."""

    component: str
    alpha: float
    proposal: Proposal
    normalizer: float
    """Ẑ_c = mean of h_c(x) 1{x in c} over the stage's normaliser draws from P_X (π_c E_c[h_c])."""
    normalizer_variance: float
    normalizer_samples: int
    floor_mass: float
    """P_X's mass in c where h_c = h_min (from the normaliser draws)."""
    normalizer_min_acceptance: float
    proposal_draws: int
    failure: np.ndarray
    acceptance: np.ndarray
    f: np.ndarray
    """The AVF at the cell's episodes (for the next stage's recalibration)."""

    @property
    def episodes(self) -> int:
        return len(self.acceptance)


@dataclass
class Stage:
    """One stage: its weight λ_k = n_k / T (fixed in advance), its cells and its own estimate of p."""

    weight: float
    cells: list[Cell]
    estimate: Estimate

    @property
    def episodes(self) -> int:
        return sum(cell.episodes for cell in self.cells)


@dataclass(frozen=True)
class StagedPlan:
    """The stages an :class:`~advgym.estimation.stratified.AdaptiveAVFEstimator` ran (cf. ``ProposalPlan``).

    The episodes' proposals, normalisers and stage weights, to estimate p from any outcomes of them
    (see :mod:`advgym.estimation.stratified`).
    """

    stages: list[Stage]
    description: str = ""
    """How the estimator split and staged its episodes and chose α
    (:meth:`~advgym.estimation.stratified.AdaptiveAVFEstimator.describe`)."""

    def running_p(self, failure: np.ndarray) -> np.ndarray:
        """No running estimate: a prefix inside a stage is no estimate (:meth:`estimate` takes whole stages)."""
        raise EstimationError(
            "a stratified or staged design is fixed for its own T (its allocation and stages depend on it), "
            "so a prefix of its episodes is no estimate; run it again with episodes=t"
        )

    @property
    def stage_ends(self) -> list[int]:
        """The episode count at the end of each stage: the prefixes :meth:`estimate` takes."""
        return np.cumsum([stage.episodes for stage in self.stages]).tolist()

    @property
    def weights(self) -> np.ndarray:
        """Each episode's importance weight w_t = n_k Ẑ_kc / (n_kc h_t), so that p̂ = mean(w_t C_t), in episode order."""
        return np.concatenate([stage.episodes * cell.normalizer / (cell.episodes * cell.acceptance)
                               for stage in self.stages for cell in stage.cells])  # fmt: skip

    def estimate(self, failure: np.ndarray, confidence: float = 0.95) -> Estimate:
        """:func:`combine` of the stages with the outcomes C_t = ``failure[t]`` of their episodes, in episode order.

        A prefix that ends a stage gives the estimate of the stages so far (weights n_k / their episodes,
        as fixed in advance as n_k / T): unbiased, the estimate the run had then. Other prefixes raise.
        """
        c = np.asarray(failure, dtype=bool).reshape(-1)
        ends = self.stage_ends
        if len(c) not in ends:
            raise ValueError(
                f"a staged estimate takes the outcomes of whole stages ({', '.join(map(str, ends))} episodes), "
                f"got {len(c)}"
            )
        done: list[tuple[float, list[Cell]]] = []
        offset = 0
        for stage in self.stages[: ends.index(len(c)) + 1]:
            cells = []
            for cell in stage.cells:
                cells.append(dataclasses.replace(cell, failure=c[offset : offset + cell.episodes]))
                offset += cell.episodes
            done.append((stage.episodes / len(c), cells))
        return combine(done, confidence)

    def to_dict(self) -> dict[str, object]:
        """JSON-able: the design in words and, per stage, its weight, estimate and allocation over the components."""
        return {
            "estimator": METHOD,
            "description": self.description,
            "stages": [
                {"stage": k, "episodes": stage.episodes, "weight": stage.weight, "p": stage.estimate.p,
                 "ci_low": stage.estimate.ci_low, "ci_high": stage.estimate.ci_high,
                 "cells": [{"component": cell.component, "episodes": cell.episodes,
                            "failures": int(cell.failure.sum()), "alpha": cell.alpha,
                            "normalizer": cell.normalizer, "normalizer_samples": cell.normalizer_samples,
                            "floor_mass": cell.floor_mass, "proposal_draws": cell.proposal_draws}
                           for cell in stage.cells]}
                for k, stage in enumerate(self.stages, start=1)
            ],
        }  # fmt: skip


def allocate(episodes: int, weights: np.ndarray, min_share: float) -> np.ndarray:
    """Split ``episodes`` over cells ∝ ``weights``, each getting at least max(1, ⌈min_share · episodes⌉).

    Largest remainders, so the counts sum to ``episodes`` exactly.
    """
    w = np.asarray(weights, dtype=np.float64)
    k = len(w)
    least = max(1, math.ceil(min_share * episodes))
    if least * k > episodes:
        least = 1
    if k > episodes:
        raise ValueError(f"{episodes} episodes cannot give each of {k} components one; use at least {k} per stage")
    rest = episodes - least * k
    share = w / w.sum() if w.sum() > 0 else np.full(k, 1.0 / k)
    exact = rest * share
    n = np.floor(exact).astype(np.int64)
    n[np.argsort(-(exact - n), kind="stable")[: rest - int(n.sum())]] += 1
    return n + least


def sample_cell(
    sample_components: ComponentSampler,
    score: Callable[[np.ndarray], np.ndarray],
    component: str,
    h: Proposal,
    n: int,
    rng: np.random.Generator,
    batch_size: int,
    expected_rate: float = 0.01,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Draw n items from q_c ∝ h 1_c P_X by rejection: (items, h, f, P_X draws up to the n-th acceptance).

    ``expected_rate`` (the pilot's π_c E_c[h]) only sizes the first batch of draws.
    """
    kept, kept_h, kept_f = [], [], []
    accepted = draws = 0
    while accepted < n:
        rate = (accepted + 1) / (draws + 1) if draws else max(expected_rate, 1e-6)
        size = int(min(max(1.2 * (n - accepted) / rate, 256), batch_size))
        items, labels = sample_components(size, rng)
        member = np.flatnonzero(np.asarray(labels) == component)  # the AVF is asked only about c's draws
        f = np.zeros(size)
        f[member] = score(items[member])
        hv = np.zeros(size)
        hv[member] = h(f[member])
        idx = np.flatnonzero(rng.random(size) < hv)[: n - accepted]
        draws += size if accepted + len(idx) < n else int(idx[-1]) + 1
        kept.append(items[idx])
        kept_h.append(hv[idx])
        kept_f.append(f[idx])
        accepted += len(idx)
        if draws > 10**10:
            raise RuntimeError(f"rejection sampling in component {component!r} made 1e10 draws; it is ~never drawn")
    return np.concatenate(kept), np.concatenate(kept_h), np.concatenate(kept_f), draws


def cell_normalizers(
    sample_components: ComponentSampler,
    score: Scorer,
    props: dict[str, Proposal],
    names: list[str],
    m: int,
    rng: np.random.Generator,
    *,
    batch_size: int,
    pilot_samples: int,
) -> dict[str, tuple[float, float, int, float, float]]:
    """Per component: (Ẑ_c, Var(Ẑ_c), m, floor mass, smallest h in c) from m fresh draws of P_X.

    ``pilot_samples`` (the draws that named the components) is for the error when a draw meets
    a component that is not among ``names``.
    """
    total = dict.fromkeys(names, 0.0)
    total_sq, floor, lowest, done = dict(total), dict.fromkeys(names, 0), dict.fromkeys(names, 1.0), 0
    while done < m:
        items, labels = sample_components(min(batch_size, m - done), rng)
        labels = np.asarray(labels)
        members = {c: labels == c for c in names}
        if sum(int(member.sum()) for member in members.values()) < len(labels):
            unseen = sorted(set(labels[~np.logical_or.reduce(list(members.values()))].tolist()))
            raise ValueError(
                f"P_X component(s) {unseen} never appeared in the pilot of {pilot_samples} draws, "
                "so the stratified estimate would leave them out; raise pilot_samples"
            )
        f = batched_scores(score, items, batch_size)
        for c, member in members.items():
            if not member.any():
                continue
            hv = props[c](f[member])
            total[c] += float(hv.sum())
            total_sq[c] += float((hv * hv).sum())
            floor[c] += int(np.sum(hv <= props[c].min_acceptance * (1 + 1e-9)))
            lowest[c] = min(lowest[c], float(hv.min()))
        done += len(labels)
    out = {}
    for c in names:
        z = total[c] / m
        if z <= 0.0:
            raise RuntimeError(f"no normaliser draw fell in component {c!r}; raise normalizer_samples")
        var = max(total_sq[c] / m - z * z, 0.0) / max(m - 1, 1)
        out[c] = (z, var, m, floor[c] / m, lowest[c])
    return out


def batched_scores(score: Scorer, items: np.ndarray, batch_size: int) -> np.ndarray:
    """The AVF's f at every item, ``batch_size`` at a time, checked."""
    parts = [checked_probabilities(score(items[i : i + batch_size]), len(items[i : i + batch_size]))
             for i in range(0, len(items), batch_size)]  # fmt: skip
    return np.concatenate(parts) if parts else np.zeros(0)


def combine(stages: list[tuple[float, list[Cell]]], confidence: float = 0.95) -> Estimate:
    """The estimate Σ_k λ_k Σ_c Ẑ_kc mean(C / h) of stages (λ_k, cells), with its intervals (module docstring)."""
    delta = 1.0 - confidence
    p = var = step = 0.0
    multipliers, failing = [], []
    certified = math.inf
    total = sum(cell.episodes for _, cells in stages for cell in cells)
    # The heaviest failure seen, as its share of p̂: λ_k Ẑ_kc / (h n_kc).
    heaviest = max(
        (lam * cell.normalizer / (float(cell.acceptance[cell.failure].min()) * cell.episodes)
         for lam, cells in stages for cell in cells if cell.failure.any()),
        default=0.0,
    )  # fmt: skip
    for lam, cells in stages:
        bound = 0.0
        for cell in cells:
            c, h, n, z, var_z = cell.failure, cell.acceptance, cell.episodes, cell.normalizer, cell.normalizer_variance
            s = c / h
            s_bar, var_s = float(s.mean()), (float(s.var(ddof=1)) / n if n > 1 else 0.0)
            p += lam * z * s_bar
            var += lam * lam * (z * z * var_s + s_bar * s_bar * var_z + var_s * var_z)
            w_star, _ = unseen_failure_weight(
                c, h, z, var_z, min_acceptance=cell.proposal.min_acceptance, floor_mass=cell.floor_mass,
                normalizer_min_acceptance=cell.normalizer_min_acceptance, confidence=confidence,
            )  # fmt: skip
            if heaviest > 0.0 and not c.any():  # as heavy as 5x the heaviest failure seen, up to the cell's heaviest
                step = max(step, min(TAIL_FACTOR * heaviest, lam * z / (float(h.min()) * n)))
            else:
                step = max(step, lam * w_star / n)
            multipliers.append(lam * z / (h * n))
            failing.append(c)
            cell_confidence = 1.0 - delta * n / total  # δ_kc = δ n_kc / T: the union bound spends δ in all
            bound += certified_upper_bound(
                c, h, z, var_z, min_acceptance=cell.proposal.min_acceptance, normalizer_samples=cell.normalizer_samples,
                normalizer_min_acceptance=cell.normalizer_min_acceptance, confidence=cell_confidence,
            )  # fmt: skip
        certified = min(certified, bound)
    low, high = gamma_interval(p, var, step, confidence)
    w, c_all = np.concatenate(multipliers), np.concatenate(failing)
    fw = w[c_all]
    k = int(c_all.sum())
    warnings = failure_weight_warnings(total, fw, high)
    if p > 1.0:
        warnings.append(f"the importance-sampling mean {p:.3g} exceeds 1 (too few episodes); p reported as 1")
        p = 1.0
    details = WeightDetails(
        float(w.sum() ** 2 / (w * w).sum()), float(fw.sum() ** 2 / (fw * fw).sum()) if k else 0.0,
        float(total * fw.max()) if k else None,
        proposal_draws=sum(cell.proposal_draws for _, cells in stages for cell in cells),
    )  # fmt: skip
    return Estimate(p, math.sqrt(var), low, high, confidence, total, k, METHOD, warnings=tuple(warnings),
                    certified_high=min(1.0, certified), assumption=ADAPTIVE_INTERVAL_ASSUMPTION,
                    details=details)  # fmt: skip


ALPHA_CANDIDATES = (0.25, 0.5, 1.0)
"""The exponents ``alpha="pilot"`` chooses among (those of the benchmark's α table)."""
_PILOT_STREAM, _PROPOSAL_STREAM, _NORMALIZER_STREAM = 31, 32, 33
_FIRST_ALPHA = 0.5


def has_components(wrapper: InitialConditionWrapper) -> bool:
    """Whether the wrapper's P_X is a mixture it names (what ``stratify`` stratifies by), not the one ``"P_X"``."""
    _, labels = wrapper.sample_components(16, np.random.default_rng([0, _PILOT_STREAM]))
    return set(np.asarray(labels, dtype=str).tolist()) != {"P_X"}


class AdaptiveAVFEstimator(Estimator):
    """The AVF estimator, stratified by P_X's components, in adaptive stages, with α from a pilot stage.

    See the module docstring for what it estimates and why it is unbiased for any AVF.

    Args:
        avf: Any object with ``predict(x, theta=None)``; None when the seam carries the AVF's f (``Seam.score``).
        alpha: The proposal's exponent, or ``"pilot"``: ½ in the first stage, then per component the
            best of :data:`ALPHA_CANDIDATES` by the earlier stages' episodes.
        floor: ε as a fraction of E_{P_X}[f^α] over all of P_X, one ε for every component (the plain
            :class:`~advgym.estimation.importance.AVFEstimator`'s ε; see the module docstring).
        stratify: Stratify by the components of ``sample_components`` (else one component, P_X).
        stages: Number of stages (1: no adaptation).
        first_stage: The first stage's share of the episodes (the rest split evenly over the others).
        min_share: Every component gets at least this share of each stage (and at least one episode).
        alpha_min_failures: Failures a component's earlier episodes must hold before its α is chosen.
        pilot_samples: P_X draws (no episodes) that fix the components, their shares, ε, the caps and
            the AVF's mean rate per component.
        normalizer_samples: m per stage; default: as many as each cell's p̂_c needs, by the plain AVF
            estimator's rule (:meth:`~advgym.estimation.importance.AVFEstimator.default_normalizer_samples`
            with the cell's episodes and the component's share), the most over the cells.
        confidence: Interval level.
        batch_size: AVF evaluations per call.

    """

    name = METHOD

    def __init__(
        self,
        avf: AVFLike | None,
        alpha: float | str = "pilot",
        floor: float = 0.1,
        stratify: bool = True,
        stages: int = 2,
        first_stage: float = 0.25,
        min_share: float = 0.02,
        alpha_min_failures: int = 5,
        pilot_samples: int = 20_000,
        normalizer_samples: int | None = None,
        confidence: float = 0.95,
        batch_size: int = 65536,
    ) -> None:
        check_alpha(alpha, pilot=True)
        if not (isinstance(stages, int) and stages >= 1):
            raise EstimationError(f"stages must be a positive integer, got {stages!r}")
        if not 0.0 < first_stage <= 1.0 or (stages > 1 and first_stage == 1.0):
            raise EstimationError(f"first_stage must be in (0, 1) (the first stage's share), got {first_stage!r}")
        if not 0.0 <= min_share <= 1.0:
            raise EstimationError(f"min_share must be in [0, 1], got {min_share!r}")
        check_confidence(confidence)
        self.avf, self.alpha, self.floor = avf, alpha, float(floor)
        self.stratify, self.stages, self.first_stage = bool(stratify), int(stages), float(first_stage)
        self.min_share, self.alpha_min_failures = float(min_share), int(alpha_min_failures)
        self.pilot_samples, self.normalizer_samples = int(pilot_samples), normalizer_samples
        self.confidence, self.batch_size = confidence, int(batch_size)

    def describe(self) -> str:
        """One line: how the episodes are split over components and stages and how α is chosen (for reports)."""
        split = (
            f"stratified by P_X component (Neyman: n_c ∝ π_c √r_c, r_c the AVF's mean rate in c recalibrated by the "
            f"earlier stages' failures; at least {self.min_share:.0%} of a stage each)"
            if self.stratify
            else "one component (P_X, not stratified)"
        )
        if self.stages == 1:
            staged = "in 1 stage"
        else:
            rest = (
                f"{1 - self.first_stage:.0%}" if self.stages == 2 else f"the rest split evenly over {self.stages - 1}"
            )
            staged = (f"in {self.stages} stages of sizes fixed in advance ({self.first_stage:.0%} of the episodes, "
                      f"then {rest}; each stage's proposals from the outcomes of those before it), combined with the "
                      "weights n_k / T")  # fmt: skip
        if self.alpha != "pilot":
            alpha = f"α = {float(self.alpha):g}"
        elif self.stages == 1:
            alpha = "α = ½"
        else:
            candidates = ", ".join(f"{a:g}" for a in ALPHA_CANDIDATES)
            alpha = (f"α = ½ in the first stage, then per component the one of {candidates} with the smallest "
                     f"estimated second moment once it has seen {self.alpha_min_failures} failures")  # fmt: skip
        return f"{split}, {staged}; {alpha}"

    def component_names(self, sample_components: ComponentSampler, seed: int = 0) -> list[str]:
        """The components of P_X that :meth:`run`'s pilot draws meet (with the same ``seed``): the strata."""
        _, labels = sample_components(self.pilot_samples, np.random.default_rng([seed, _PILOT_STREAM]))
        return sorted({str(c) for c in np.asarray(labels).tolist()})

    def minimum_episodes(self, components: int) -> int:
        """The smallest budget T whose every stage has at least one episode per component."""
        episodes = max(1, components)
        while int(self.stage_sizes(episodes).min()) < components:
            episodes += 1
        return episodes

    def stage_sizes(self, episodes: int) -> np.ndarray:
        """n_k for each stage, fixed by T alone (so λ_k = n_k / T is fixed before any episode)."""
        if self.stages == 1:
            return np.array([episodes])
        first = max(1, round(self.first_stage * episodes))
        rest = allocate(episodes - first, np.ones(self.stages - 1), 0.0)
        return np.concatenate([[first], rest])

    def _proposal(self, f: np.ndarray, alpha: float, f_all: np.ndarray) -> Proposal:
        """Acceptance h for exponent α in one component: the cap from its pilot values ``f``, ε from all, ``f_all``."""
        return AVFEstimator(None, alpha=alpha, floor=self.floor).proposal(f, reference=f_all)

    def _choose_alpha(
        self, component: str, f_pilot: np.ndarray, share: float, past: list[Cell], f_all: np.ndarray
    ) -> float:
        """α for the next stage in ``component``: ½, or the candidate with the smallest estimated second moment."""
        if self.alpha != "pilot":
            return float(self.alpha)
        cells = [c for c in past if c.component == component]
        if sum(int(c.failure.sum()) for c in cells) < self.alpha_min_failures:
            return _FIRST_ALPHA
        best, best_m = _FIRST_ALPHA, math.inf
        for a in ALPHA_CANDIDATES:
            h = self._proposal(f_pilot, a, f_all)
            z = share * float(h(f_pilot).mean())  # Ẑ_c for q_α, from the pilot
            # E_{P_X}[C 1_c / h_α] by reweighting each earlier episode by its own weight Ẑ / h.
            terms = [c.failure * (c.normalizer / c.acceptance) / h(c.f) for c in cells]
            moment = z * float(np.concatenate(terms).mean())
            if moment < best_m:
                best, best_m = a, moment
        return best

    def run(self, seam: Seam, *, episodes: int, seed: int = 0) -> EstimationRecord:
        """Run the stages on the seam and estimate p.

        Args:
            seam: P_X with each draw's component (``sample_components``; needed with ``stratify``, else
                ``sample`` will do), the episodes (``evaluate``) and the AVF's f (``score``; None: this
                estimator's AVF at the final agent).
            episodes: T, over all stages and components.
            seed: Fixes the pilot, the proposals, the normalisers and every episode seed.

        """
        check_run_args(episodes, seed, planned=True)
        score = seam.score if seam.score is not None else self.scorer()
        if score is None:
            raise EstimationError("this AdaptiveAVFEstimator has no AVF; give the seam a score (the AVF's f at items)")
        sample_components = seam.sample_components
        if sample_components is None or not self.stratify:
            if seam.sample is None and sample_components is None:
                raise EstimationError("the seam needs sample (P_X) or sample_components (P_X with components)")
            sample_components = _one_component(seam.sample, sample_components)
        evaluate = seam.evaluate
        items, labels = sample_components(self.pilot_samples, np.random.default_rng([seed, _PILOT_STREAM]))
        labels = np.asarray(labels)
        f_pilot = batched_scores(score, items, self.batch_size)
        names = sorted({str(c) for c in labels.tolist()})
        share = {c: float(np.mean(labels == c)) for c in names}
        rate = {c: float(f_pilot[labels == c].mean()) for c in names}
        seeds_all = episode_seeds(seed, int(episodes))
        stages: list[Stage] = []
        past: list[Cell] = []
        ran: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        start = 0
        for k, n_k in enumerate(self.stage_sizes(int(episodes))):
            f_c = {c: f_pilot[labels == c] for c in names}
            alphas = {c: self._choose_alpha(c, f_c[c], share[c], past, f_pilot) for c in names}
            props = {c: self._proposal(f_c[c], alphas[c], f_pilot) for c in names}
            kappa = {c: _recalibration(c, past) for c in names}
            weights = np.array([share[c] * math.sqrt(max(kappa[c] * rate[c], 0.0)) for c in names])
            counts = allocate(int(n_k), weights, self.min_share)
            m = self.normalizer_samples or max(
                AVFEstimator.default_normalizer_samples(props[c](f_c[c]), int(n_c), f_c[c], share[c])
                for c, n_c in zip(names, counts, strict=True)
            )
            norm = cell_normalizers(sample_components, score, props, names, m,
                                    np.random.default_rng([seed, _NORMALIZER_STREAM, k]),
                                    batch_size=self.batch_size, pilot_samples=self.pilot_samples)  # fmt: skip
            cells, stage_items = [], []
            for j, (c, n_c) in enumerate(zip(names, counts, strict=True)):
                rng = np.random.default_rng([seed, _PROPOSAL_STREAM, k, j])
                expected = share[c] * float(props[c](f_c[c]).mean())
                x, h, f, draws = sample_cell(
                    sample_components, score, c, props[c], int(n_c), rng, self.batch_size, expected
                )
                stage_items.append(x)
                cells.append(Cell(c, alphas[c], props[c], *norm[c], draws, np.zeros(0, bool), h, f))
            x_k = np.concatenate(stage_items)
            seeds_k = seeds_all[start : start + int(n_k)]
            c_k = run_episodes(evaluate, x_k, seeds_k)
            offset = 0
            for cell in cells:
                cell.failure = c_k[offset : offset + cell.episodes]
                offset += cell.episodes
            stages.append(Stage(float(n_k) / episodes, cells, combine([(1.0, cells)], self.confidence)))
            ran.append((x_k, seeds_k, c_k, np.concatenate([cell.acceptance for cell in cells])))
            past += cells
            start += int(n_k)
        estimate = combine([(s.weight, s.cells) for s in stages], self.confidence)
        components = np.concatenate([np.repeat(cell.component, cell.episodes) for s in stages for cell in s.cells])
        return EstimationRecord(
            self.name, np.concatenate([r[0] for r in ran]), np.concatenate([r[1] for r in ran]),
            np.concatenate([r[2] for r in ran]), estimate, acceptance=np.concatenate([r[3] for r in ran]),
            plan=StagedPlan(stages, self.describe()), labels=components,
        )  # fmt: skip


def _one_component(sample: Sampler | None, sample_components: ComponentSampler | None) -> ComponentSampler:
    """P_X as one component, ``"P_X"`` (stratification off)."""

    def draw(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        items = sample(n, rng) if sample is not None else sample_components(n, rng)[0]  # type: ignore[misc]
        return items, np.full(len(items), "P_X")

    return draw


def _recalibration(component: str, past: list[Cell]) -> float:
    """κ_c = (failures seen in c + 1) / (Σ f over the episodes run in c + 1): the AVF's rate level, recalibrated."""
    cells = [c for c in past if c.component == component]
    seen = sum(int(c.failure.sum()) for c in cells)
    expected = sum(float(c.f.sum()) for c in cells)
    return (seen + 1.0) / (expected + 1.0)
