"""The cells of a stratified, staged AVF estimate: what one holds, how it is drawn, what the cells estimate.

:class:`~advgym.estimation.stratified.AdaptiveAVFEstimator` runs its episodes in *cells*, one per component c
of P_X in each stage k. A :class:`Cell` holds its fixed proposal h_kc (its exponent α and floor),
its n_kc episodes, drawn by rejection from q_kc ∝ h_kc 1_c P_X (:func:`sample_cell`), and its own
normaliser Ẑ_kc, the mean of h_kc 1_c over fresh P_X draws (:func:`cell_normalizers`); a
:class:`Stage` holds its cells and its weight λ_k = n_k / T. :func:`allocate` splits a stage's
episodes over its cells, and :func:`combine` turns cells with outcomes into the estimate
p̂ = Σ_k λ_k Σ_c Ẑ_kc mean(C / h) and its intervals; a run's stages are its :class:`StagedPlan`,
which re-estimates p from any outcomes of the same episodes. How the estimator chooses the cells
(allocation weights, α, stage sizes) and why p̂ is unbiased: :mod:`advgym.estimation.stratified`, which
imports these names from here (``from advgym.estimation.stratified import StagedPlan`` works as well).

The headline interval is the Fay–Feuer gamma interval (:func:`~advgym.estimation.estimates.gamma_interval`)
of the weighted sum, with variance Σ_k λ_k² Σ_c Var(p̂_kc) and the "one more failure" of the
heaviest cell: in a cell with failures, the rule of the plain estimator
(:func:`~advgym.estimation.estimates.unseen_failure_weight`); in a cell without, the same assumption — an
unseen failure weighs at most :data:`~advgym.estimation.estimates.TAIL_FACTOR` (5) times the heaviest failure
seen in any cell, as a share of p̂, and no more than the cell's heaviest episode; with no failure
anywhere, the largest possible weight. It rests on the AVF covering the failure regions, as the
plain estimator's does. (Fay and Feuer's own rule for strata, the largest weight of any stratum,
with or without events, made it 35× p wide on CartPole's final agent, where the nominal component
never fails.) ``certified_high`` assumes nothing: a union bound over
the cells, each with :func:`~advgym.estimation.estimates.certified_upper_bound` (the floor bounds every
weight in its own cell) at δ n_kc / T, summed over components, the smallest over stages.
:data:`ADAPTIVE_INTERVAL_ASSUMPTION` says this in one line (``Estimate.assumption``).

Example:
    >>> import numpy as np
    >>> from advgym.estimation.cells import allocate
    >>> allocate(10, np.array([1.0, 3.0]), min_share=0.1).tolist()  # one each, the other 8 split 1 : 3
    [3, 7]

"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from advgym.engine.sampling import ComponentSampler, Scorer, checked_probabilities
from advgym.estimation.estimates import (
    TAIL_FACTOR,
    Estimate,
    certified_upper_bound,
    failure_weight_warnings,
    gamma_interval,
    unseen_failure_weight,
)
from advgym.estimation.proposal import Proposal

__all__ = [
    "ADAPTIVE_INTERVAL_ASSUMPTION",
    "METHOD",
    "Cell",
    "Stage",
    "StagedPlan",
    "allocate",
    "batched_scores",
    "cell_normalizers",
    "combine",
    "sample_cell",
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

    def to_dict(self) -> dict[str, Any]:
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
    return Estimate(
        p, math.sqrt(var), low, high, confidence, total, k, METHOD,
        effective_sample_size=float(w.sum() ** 2 / (w * w).sum()),
        failure_effective_sample_size=float(fw.sum() ** 2 / (fw * fw).sum()) if k else 0.0,
        max_weight=float(total * fw.max()) if k else None,
        proposal_draws=sum(cell.proposal_draws for _, cells in stages for cell in cells),
        warnings=warnings, certified_high=min(1.0, certified),
        assumption=ADAPTIVE_INTERVAL_ASSUMPTION,
    )  # fmt: skip
