"""The AVF estimator with proposals that use P_X's components and the evaluation's own first episodes.

:class:`AdaptiveAVFEstimator` estimates p = E_{P_X}[C] as :class:`~advgym.estimation.estimators.AVFEstimator`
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
over the stage × component cells). :mod:`advgym.estimation.cells` gives both in full, with the cells
themselves (:class:`Cell`, :class:`Stage`), :func:`allocate` and :func:`combine`.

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
    >>> from advgym.estimation.stratified import AdaptiveAVFEstimator
    >>> def sample_components(n, rng):  # P_X: uniform on [0, 1]; two components by the draw
    ...     x = rng.random((n, 1))
    ...     return x, np.where(x[:, 0] < 0.9, "safe", "risky").astype(object)
    >>> evaluate = lambda xs, seeds: (xs[:, 0] > 0.99) & (seeds % 2 == 0)  # p = 0.005
    >>> est = AdaptiveAVFEstimator(None).run(
    ...     None, evaluate, sample_components=sample_components, episodes=400, seed=0,
    ...     score=lambda xs: np.clip(xs[:, 0] - 0.9, 0.001, 1.0)).estimate
    >>> est.method, est.episodes, bool(est.ci_low < 0.005 < est.ci_high)
    ('avf-adaptive', 400, True)

"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from advgym.engine.envs import EnvLike
from advgym.engine.rollout import episode_seeds
from advgym.engine.sampling import (
    ComponentSampler,
    Evaluator,
    Sampler,
    Scorer,
    check_initial_condition_names,
    check_run_args,
    live,
    observed,
    run_episodes,
)
from advgym.estimation.cells import (
    ADAPTIVE_INTERVAL_ASSUMPTION,
    METHOD,
    Cell,
    Stage,
    StagedPlan,
    allocate,
    batched_scores,
    cell_normalizers,
    combine,
    sample_cell,
)
from advgym.estimation.estimates import Estimate, check_confidence
from advgym.estimation.estimators import AVFEstimator
from advgym.estimation.proposal import EstimationRecord, Proposal

__all__ = [
    "ADAPTIVE_INTERVAL_ASSUMPTION",
    "ALPHA_CANDIDATES",
    "AdaptiveAVFEstimator",
    "Cell",
    "Stage",
    "StagedEstimationRecord",
    "StagedPlan",
    "allocate",
    "has_components",
]

ALPHA_CANDIDATES = (0.25, 0.5, 1.0)
"""The exponents ``alpha="pilot"`` chooses among (those of the benchmark's α table)."""
_PILOT_STREAM, _PROPOSAL_STREAM, _NORMALIZER_STREAM = 31, 32, 33
_FIRST_ALPHA = 0.5


@dataclass
class StagedEstimationRecord(EstimationRecord):
    """An :class:`~advgym.estimation.proposal.EstimationRecord` with the stages and cells that made the estimate."""

    stages: list[Stage] = field(default_factory=list)
    components: np.ndarray | None = None
    """The P_X component of each episode, in episode order."""

    def running_p(self) -> np.ndarray:
        raise ValueError(
            "a stratified or staged design is fixed for its own T (its allocation and stages depend on it), "
            "so a prefix of its episodes is no estimate; run it again with episodes=t"
        )


def has_components(wrapper: Any) -> bool:
    """Whether the wrapper's P_X is a mixture it names (what ``stratify`` stratifies by), not the one ``"P_X"``."""
    _, labels = wrapper.sample_components(16, np.random.default_rng([0, _PILOT_STREAM]))
    return set(np.asarray(labels, dtype=str).tolist()) != {"P_X"}


class AdaptiveAVFEstimator:
    """The AVF estimator, stratified by P_X's components, in adaptive stages, with α from a pilot stage.

    See the module docstring for what it estimates and why it is unbiased for any AVF.

    Args:
        avf: Any object with ``predict(x, theta=None)``; None if ``score`` is passed to :meth:`run`.
        alpha: The proposal's exponent, or ``"pilot"``: ½ in the first stage, then per component the
            best of :data:`ALPHA_CANDIDATES` by the earlier stages' episodes.
        floor: ε as a fraction of E_{P_X}[f^α] over all of P_X, one ε for every component (the plain
            :class:`~advgym.estimation.estimators.AVFEstimator`'s ε; see the module docstring).
        stratify: Stratify by the components of ``sample_components`` (else one component, P_X).
        stages: Number of stages (1: no adaptation).
        first_stage: The first stage's share of the episodes (the rest split evenly over the others).
        min_share: Every component gets at least this share of each stage (and at least one episode).
        alpha_min_failures: Failures a component's earlier episodes must hold before its α is chosen.
        pilot_samples: P_X draws (no episodes) that fix the components, their shares, ε, the caps and
            the AVF's mean rate per component.
        normalizer_samples: m per stage; default: as many as each cell's p̂_c needs, by the plain AVF
            estimator's rule (:meth:`~advgym.estimation.estimators.AVFEstimator.default_normalizer_samples`
            with the cell's episodes and the component's share), the most over the cells.
        confidence: Interval level.
        batch_size: AVF evaluations per call.

    """

    name = METHOD

    def __init__(
        self,
        avf: Any,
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
        if alpha != "pilot" and not (isinstance(alpha, (int, float)) and alpha > 0.0):
            raise ValueError(f"alpha must be a positive number or 'pilot', got {alpha!r}")
        if not (isinstance(stages, int) and stages >= 1):
            raise ValueError(f"stages must be a positive integer, got {stages!r}")
        if not 0.0 < first_stage <= 1.0 or (stages > 1 and first_stage == 1.0):
            raise ValueError(f"first_stage must be in (0, 1) (the first stage's share), got {first_stage!r}")
        if not 0.0 <= min_share <= 1.0:
            raise ValueError(f"min_share must be in [0, 1], got {min_share!r}")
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

    def run(
        self,
        sample: Sampler | None,
        evaluate: Evaluator,
        *,
        episodes: int,
        seed: int = 0,
        score: Scorer | None = None,
        theta: Any = None,
        sample_components: ComponentSampler | None = None,
    ) -> StagedEstimationRecord:
        """Run the stages on the seam and estimate p.

        Args:
            sample: P_X (``sample(n, rng)``); used when ``sample_components`` is None.
            evaluate: Runs episodes (``evaluate(items, seeds)``).
            episodes: T, over all stages and components.
            seed: Fixes the pilot, the proposals, the normalisers and every episode seed.
            score: f at each item (default: this estimator's AVF at ``theta``).
            theta: The agent's θ for the AVF (None: the final agent); ignored with ``score``.
            sample_components: P_X with each draw's component (needed with ``stratify``).

        """
        check_run_args(episodes, seed, planned=True)
        score = AVFEstimator(self.avf).scorer(theta) if score is None else score
        if sample_components is None or not self.stratify:
            if sample is None and sample_components is None:
                raise ValueError("pass sample= (P_X) or sample_components= (P_X with components)")
            draw = sample_components
            sample_components = _one_component(sample, draw)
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
        return StagedEstimationRecord(
            self.name, np.concatenate([r[0] for r in ran]), np.concatenate([r[1] for r in ran]),
            np.concatenate([r[2] for r in ran]), estimate, acceptance=np.concatenate([r[3] for r in ran]),
            stages=stages, components=components,
        )  # fmt: skip

    def estimate(
        self,
        policy: Any,
        env: EnvLike,
        *,
        episodes: int,
        seed: int = 0,
        workers: int | None = None,
        theta: Any = None,
        progress: bool = True,
        engine: Any = None,
        on_outcome: Callable[[Any], None] | None = None,
        backend: str = "local",
    ) -> Estimate:
        """Estimate p for ``policy`` in ``env`` (:meth:`run` on a live engine, the wrapper's components)."""
        check_run_args(episodes, seed)
        with live(policy, env, workers=workers, backend=backend, engine=engine, progress=progress) as seam:
            check_initial_condition_names(
                getattr(self.avf, "initial_condition_names", None), seam.initial_condition_names, "the AVF"
            )
            evaluate = observed(seam.evaluate, on_outcome)
            return self.run(
                seam.sample, evaluate, episodes=episodes, seed=seed, theta=theta,
                sample_components=seam.sample_components,
            ).estimate  # fmt: skip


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
