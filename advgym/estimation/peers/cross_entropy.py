"""Cross-entropy adaptive importance sampling: the peer method of O'Kelly et al. (NeurIPS 2018).

Rubinstein's cross-entropy (CE) method for rare events (Rubinstein & Kroese, *The Cross-Entropy
Method*, 2004, §3.4; O'Kelly, Sinha, Namkoong, Duchi & Tedrake, "Scalable end-to-end autonomous
vehicle testing via rare-event simulation", NeurIPS 2018, Algorithm 1), steered by each episode's
robustness r (≤ 0 at a failure):

1. *Adaptive stages.* Draw ``stage_size`` episodes from the current proposal q_k (a defensive
   mixture β P_X + (1 - β) g_k, g_0 = P_X), set the level γ_k = max(ρ-quantile of r, 0), and fit
   g_{k+1} by weighted maximum likelihood to the episodes with r ≤ γ_k, weighted by p_X / q_k (a
   Gaussian mixture over the latent space of :mod:`advgym.estimation.peers.space`). The elite are taken from
   every stage so far (each episode with its own stage's weight): with a few dozen per stage the
   fit would otherwise narrow onto part of the failure region. Each fitted covariance is widened
   by ``inflation`` (a hedge against that narrowing, which makes the weights' tail heavy). Stop once γ_k = 0 (the
   elite are failures) or the adaptation budget is spent.
2. *Final stage.* Draw the remaining episodes from q = β P_X + (1 - β) g and estimate
   p̂ = mean(w_t C_t) with the exact weights w = p_X / q ≤ 1 / β. Only this stage enters p̂, so it is
   unbiased whatever the stages fitted: E_q[w C] = E_{P_X}[C].

The interval is Fay & Feuer's gamma interval on the weighted mean with the AVF estimator's "one
more failure": up to :data:`~advgym.estimation.intervals.TAIL_FACTOR` (5) × the largest failure weight
seen, no heavier than the heaviest episode (1 / β with no failure); with the largest failure weight
seen alone, Fay and Feuer's own step, it under-covered on Synthetic-v0, as it does for the AVF
estimator; ``certified_high``
is the betting bound on y = β w C ∈ [0, 1] (Waudby-Smith & Ramdas 2023), valid at finite T with no
assumption. The hybrid starts from the AVF instead of P_X: g_0 is the mixture fitted to P_X draws
weighted by f^α (the CE projection of the AVF's proposal q ∝ f^α p_X), at no episode cost.

Example:
    >>> from advgym.estimation import CrossEntropyEstimator, RolloutOptions
    >>> from advgym.wrappers.synthetic import ConstantActionPolicy
    >>> est = CrossEntropyEstimator().estimate(ConstantActionPolicy(0), "advgym/Synthetic-v0", episodes=600,
    ...                                        rollout=RolloutOptions(workers=1, progress=False))
    >>> est.method, est.episodes
    ('cem', 600)

"""

from __future__ import annotations

import math

import numpy as np

from advgym.engine.episode import episode_seeds
from advgym.engine.sampling import (
    AVFLike,
    Scorer,
    check_run_args,
    failures_and_robustness,
    level_values,
)
from advgym.estimation.base import Estimate, EstimationError, EstimationRecord, Estimator, Seam, WeightDetails
from advgym.estimation.intervals import (
    betting_upper_bound,
    check_confidence,
    failure_weight_warnings,
    gamma_interval,
    tail_weight,
)
from advgym.estimation.peers.space import FiniteSpace, GaussianMixture, LatentSpace, seam_space
from advgym.estimation.proposal import check_alpha

__all__ = ["CEM_ASSUMPTION", "CrossEntropyEstimator"]

_STAGE_STREAM, _FINAL_STREAM, _START_STREAM = 41, 42, 43
CEM_ASSUMPTION = (
    "a gamma approximation to the weighted mean of the final stage (an unseen failure weighs at most 5x the "
    "heaviest seen); certified_high assumes nothing "
    "(the defensive mixture bounds every weight)"
)


def _draw(
    space: LatentSpace | FiniteSpace, g: GaussianMixture, beta: float, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` states from β P_X + (1 - β) g and their log p/q (exact)."""
    from_p = rng.random(n) < beta
    states = space.sample_p(n, rng)
    k = int((~from_p).sum())
    if k:
        states[~from_p] = space.sample_q(g, k, rng)
    log_ratio = space.log_ratio(g, states)
    log_q_over_p = np.logaddexp(np.log(beta), np.log1p(-beta) + log_ratio) if beta < 1 else np.zeros(n)
    return states, -log_q_over_p


class CrossEntropyEstimator(Estimator):
    """Cross-entropy adaptive importance sampling (see the module docstring): p with an interval.

    Args:
        avf: With an AVF (or a seam that carries its f, ``Seam.score``) the run is the hybrid: g_0 from the AVF.
        quantile: ρ, the fraction of each stage kept as the elite (0.1 in Rubinstein & Kroese).
        stage_size: Episodes per adaptive stage; default ``max(100, episodes // 10)``.
        adapt_fraction: At most this fraction of the episodes goes to the adaptive stages.
        defensive: β, the weight of P_X in every proposal (weights ≤ 1 / β).
        components: Gaussians in the fitted mixture (2 by default: failure regions often come in pairs).
        alpha: With an AVF (the hybrid), g_0 is fitted to P_X draws weighted by f^α.
        start_samples: P_X draws the hybrid's g_0 is fitted to.
        inflation: Factor on every fitted covariance.
        confidence: Of the interval.

    """

    name = "cem"

    def __init__(
        self,
        avf: AVFLike | None = None,
        quantile: float = 0.1,
        stage_size: int | None = None,
        adapt_fraction: float = 0.5,
        defensive: float = 0.1,
        components: int = 2,
        alpha: float = 0.5,
        start_samples: int = 20_000,
        inflation: float = 2.0,
        confidence: float = 0.95,
    ) -> None:
        if not 0.0 < quantile < 1.0:
            raise EstimationError(f"quantile must be in (0, 1), got {quantile!r}")
        if not 0.0 < defensive <= 1.0:
            raise EstimationError(f"defensive must be in (0, 1] (the weight of P_X in the proposal), got {defensive!r}")
        if not 0.0 <= adapt_fraction < 1.0:
            raise EstimationError(f"adapt_fraction must be in [0, 1), got {adapt_fraction!r}")
        check_alpha(alpha)
        check_confidence(confidence)
        self.avf = avf
        self.quantile, self.stage_size, self.adapt_fraction = quantile, stage_size, adapt_fraction
        self.defensive, self.components, self.alpha = defensive, int(components), alpha
        self.start_samples, self.confidence = int(start_samples), confidence
        if not inflation >= 1.0:
            raise EstimationError(f"inflation must be >= 1 (a factor on the fitted covariances), got {inflation!r}")
        self.inflation = float(inflation)

    def _fit(self, z: np.ndarray, w: np.ndarray, rng: np.random.Generator) -> GaussianMixture:
        g = GaussianMixture.fit(z, w, self.components, rng)
        return GaussianMixture(g.weights, g.means, g.covs * self.inflation)

    def start(self, space: LatentSpace | FiniteSpace, score: Scorer | None, seed: int) -> GaussianMixture:
        """g_0: P_X, or (with ``score``, the hybrid) the mixture fitted to P_X draws weighted by f^α."""
        if score is None:
            return GaussianMixture.standard(space.dim)
        rng = np.random.default_rng([seed, _START_STREAM])
        states = space.sample_p(self.start_samples, rng)
        f = np.asarray(score(space.items(states)), dtype=np.float64)
        w = np.maximum(f, 1e-12) ** self.alpha
        return self._fit(space.features(states), w, rng)

    def run(self, seam: Seam, *, episodes: int, seed: int = 0) -> EstimationRecord:
        """Estimate p in the seam's space (a :class:`~advgym.estimation.peers.LatentSpace` or a ``FiniteSpace``).

        ``seam.evaluate(items, seeds)`` answers with outcomes that carry ``failure`` and ``robustness``;
        the AVF's f (``seam.score``, else this estimator's AVF) makes the run the hybrid. Episode t runs
        with ``episode_seeds(seed, episodes)[t]``; stage k draws from ``default_rng([seed, 41, k])``.
        """
        check_run_args(episodes, seed, planned=True)
        space = seam_space(seam)
        evaluate = seam.evaluate
        score = seam.score if seam.score is not None else self.scorer()
        stage_size = self.stage_size or max(100, episodes // 10)
        budget = int(self.adapt_fraction * episodes)
        seeds = episode_seeds(seed, int(episodes))
        g = self.start(space, score, seed)
        parts: dict[str, list[np.ndarray]] = {"items": [], "c": [], "r": [], "stage": []}
        seen: dict[str, list[np.ndarray]] = {"z": [], "v": [], "log_w": []}
        levels: list[float] = []
        used, k = 0, 0
        while used + stage_size <= budget:
            rng = np.random.default_rng([seed, _STAGE_STREAM, k])
            states, log_w = _draw(space, g, self.defensive, stage_size, rng)
            items = space.items(states)
            c, r = failures_and_robustness(evaluate(items, seeds[used : used + stage_size]))
            v = level_values(c, r)
            gamma = max(float(np.quantile(v, self.quantile)), 0.0)
            for key, value in (("z", space.features(states)), ("v", v), ("log_w", log_w)):
                seen[key].append(value)
            all_v, all_log_w = np.concatenate(seen["v"]), np.concatenate(seen["log_w"])
            elite = all_v <= gamma
            for key, value in (("items", items), ("c", c), ("r", r), ("stage", np.full(stage_size, k))):
                parts[key].append(value)
            used, k = used + stage_size, k + 1
            levels.append(gamma)
            if elite.sum() >= 2:
                w = np.exp(all_log_w[elite] - all_log_w[elite].max())
                g = self._fit(np.concatenate(seen["z"])[elite], w, rng)
            if gamma <= 0.0:
                break
        rest = int(episodes) - used
        rng = np.random.default_rng([seed, _FINAL_STREAM])
        states, log_w = _draw(space, g, self.defensive, rest, rng)
        items = space.items(states)
        c, r = failures_and_robustness(evaluate(items, seeds[used:]))
        for key, value in (("items", items), ("c", c), ("r", r), ("stage", np.full(rest, -1))):
            parts[key].append(value)
        method = self.name + ("+avf" if score is not None else "")  # the hybrid's name, in its record and estimate
        estimate = self.weighted_estimate(c, np.exp(log_w), episodes=int(episodes), method=method)
        return EstimationRecord(
            method,
            np.concatenate(parts["items"]),
            seeds,
            np.concatenate(parts["c"]),
            estimate,
            robustness=np.concatenate(parts["r"]),
            labels=np.concatenate(parts["stage"]),
        )

    def weighted_estimate(
        self, failure: np.ndarray, weights: np.ndarray, episodes: int, method: str | None = None
    ) -> Estimate:
        """p̂ = mean(w C) over the final stage, its gamma interval and the betting bound (see the module docstring)."""
        c = np.asarray(failure, dtype=bool)
        w = np.asarray(weights, dtype=np.float64)
        n = len(c)
        y = np.where(c, w, 0.0)
        p = float(y.mean())
        var = float(y.var(ddof=1) / n) if n > 1 else 0.0
        w_max = 1.0 / self.defensive
        fw = w[c]
        step = tail_weight(fw, w) if len(fw) else w_max  # the AVF estimator's "one more failure"
        low, high = gamma_interval(p, var, step / n, self.confidence)
        certified = betting_upper_bound(np.clip(y * self.defensive, 0.0, 1.0), 1.0 - self.confidence) / self.defensive
        details = WeightDetails(
            float(w.sum() ** 2 / np.sum(w**2)), float(fw.sum() ** 2 / np.sum(fw**2)) if len(fw) else 0.0,
            float(fw.max()) if len(fw) else w_max,
        )  # fmt: skip
        return Estimate(
            p=p,
            std_error=math.sqrt(var),
            ci_low=low,
            ci_high=high,
            confidence=self.confidence,
            episodes=int(episodes),
            failures=int(c.sum()),
            method=method or self.name,
            warnings=tuple(failure_weight_warnings(n, fw, high)),
            certified_high=min(1.0, certified),
            assumption=CEM_ASSUMPTION,
            details=details,
        )
