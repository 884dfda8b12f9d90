"""P_X as a space the peer methods move in: draws, Gaussian proposals with exact weights, a P_X-reversible kernel.

Cross-entropy importance sampling and multilevel splitting (:mod:`advgym.estimation.peers.cross_entropy`,
:mod:`advgym.estimation.peers.splitting`) need more of P_X than the seam's ``sample(n, rng)``: the density ratio
q/p_X of a fitted proposal q, and a Markov kernel that leaves P_X invariant. Both work in a
*latent* space where P_X is simple:

* :class:`LatentSpace` — a live domain. The wrapper maps the unit cube to x so that a uniform point
  gives x ~ P_X (:meth:`~advgym.wrappers.InitialConditionWrapper.initial_conditions_from_uniform`);
  through Φ (the normal CDF) the latent z ~ N(0, I_k) gives x ~ P_X. A proposal is a Gaussian
  mixture g over z, its weight p/q = φ(z) / g(z) exact; the kernel is the preconditioned
  Crank–Nicolson move z' = ρ z + √(1 - ρ²) ξ, reversible for N(0, I) (Cotter et al., 2013).
  So P_X's density is never needed, only the map (CartPole, humanoid and Synthetic have one;
  highway's scenes, placed by rejection, have none).
* :class:`FiniteSpace` — a finite P_X, uniform over N items with feature rows (an outcome pool:
  the entries' x). Each column is Gaussianised by rank, z_i = Φ⁻¹((rank_i + ½) / N); a proposal
  puts q_i ∝ g(z_i) / φ(z_i) on item i, normalised exactly over the N items (the discrete analogue
  of the latent Gaussian); the kernel proposes one of the item's k nearest items (in z) and accepts
  only if the item is also among that one's k nearest (Metropolis–Hastings for the uniform law on a
  k-nearest-neighbour graph), with k = ``step`` × ``neighbours`` (at least 2) as the move's size.

Example:
    >>> import numpy as np
    >>> from advgym.estimation.peers import FiniteSpace, GaussianMixture
    >>> space = FiniteSpace(np.random.default_rng(0).random((500, 2)))
    >>> g = GaussianMixture.standard(2)
    >>> bool(np.allclose(space.log_ratio(g, np.arange(3)), 0.0))
    True

"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import special, stats

from advgym.estimation.base import EstimationError, Seam
from advgym.wrappers.base import InitialConditionWrapper

__all__ = ["FiniteSpace", "GaussianMixture", "LatentSpace", "seam_space"]

_LOG_2PI = float(np.log(2 * np.pi))


@dataclass(frozen=True)
class GaussianMixture:
    """A mixture of Gaussians over latent z: ``weights`` (K,), ``means`` (K, k), ``covs`` (K, k, k)."""

    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray

    @classmethod
    def standard(cls, dim: int) -> GaussianMixture:
        """N(0, I): P_X itself in the latent space."""
        return cls(np.ones(1), np.zeros((1, dim)), np.eye(dim)[None])

    def logpdf(self, z: np.ndarray) -> np.ndarray:
        """Log g(z) for each row of ``z``."""
        z = np.atleast_2d(z)
        parts = []
        for w, mean, cov in zip(self.weights, self.means, self.covs, strict=True):
            chol = np.linalg.cholesky(cov)
            solved = np.linalg.solve(chol, (z - mean).T)
            log_det = 2.0 * np.sum(np.log(np.diag(chol)))
            parts.append(np.log(w) - 0.5 * (np.sum(solved**2, axis=0) + log_det + z.shape[1] * _LOG_2PI))
        return np.asarray(special.logsumexp(np.stack(parts), axis=0), dtype=np.float64)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` draws, shape ``(n, k)``."""
        component = rng.choice(len(self.weights), size=n, p=self.weights)
        out = np.empty((n, self.means.shape[1]))
        for j in range(len(self.weights)):
            rows = np.flatnonzero(component == j)
            out[rows] = rng.multivariate_normal(self.means[j], self.covs[j], size=len(rows), method="cholesky")
        return out

    @classmethod
    def fit(
        cls, z: np.ndarray, weights: np.ndarray, components: int, rng: np.random.Generator, ridge: float = 1e-6
    ) -> GaussianMixture:
        """Weighted maximum likelihood (EM, 30 iterations) of a ``components``-mixture to ``z`` with ``weights``.

        This is the cross-entropy method's update: the member of the family closest in KL to the
        weighted empirical law of the elite. Covariances get ``ridge`` · I; with fewer than
        ``2 (k + 1)`` effective points per component they are diagonal.
        """
        z = np.atleast_2d(np.asarray(z, dtype=np.float64))
        w = np.asarray(weights, dtype=np.float64)
        w = w / w.sum()
        n, k = z.shape
        components = max(1, min(int(components), n))
        ess = 1.0 / float(np.sum(w**2))
        diagonal = ess / components < 2 * (k + 1)
        # k-means++ style seeding, by weight.
        centres = [z[rng.choice(n, p=w)]]
        for _ in range(components - 1):
            d2 = np.min([np.sum((z - c) ** 2, axis=1) for c in centres], axis=0) * w
            centres.append(z[rng.choice(n, p=d2 / d2.sum())] if d2.sum() > 0 else z[rng.choice(n, p=w)])
        resp = np.zeros((n, components))
        resp[np.arange(n), np.argmin([np.sum((z - c) ** 2, axis=1) for c in centres], axis=0)] = 1.0
        mixture = None
        for _ in range(30):
            rw = resp * w[:, None]
            mass = rw.sum(axis=0)
            keep = mass > 1e-12
            rw, mass = rw[:, keep], mass[keep]
            means = (rw.T @ z) / mass[:, None]
            covs = []
            for j in range(len(mass)):
                centred = z - means[j]
                cov = (rw[:, j, None] * centred).T @ centred / mass[j]
                if diagonal:
                    cov = np.diag(np.diag(cov))
                covs.append(cov + ridge * np.eye(k))
            mixture = cls(mass / mass.sum(), means, np.array(covs))
            if len(mass) == 1:
                break
            log_parts = np.stack([
                np.log(mixture.weights[j]) + cls(np.ones(1), means[j : j + 1], mixture.covs[j : j + 1]).logpdf(z)
                for j in range(len(mass))
            ], axis=1)  # fmt: skip
            resp = np.exp(log_parts - special.logsumexp(log_parts, axis=1, keepdims=True))
        assert mixture is not None
        return mixture


def _log_phi(z: np.ndarray) -> np.ndarray:
    """Log of the standard normal density N(0, I) at each row of ``z``."""
    z = np.atleast_2d(z)
    return -0.5 * (np.sum(z**2, axis=1) + z.shape[1] * _LOG_2PI)


class LatentSpace:
    """A live domain's P_X as the image of N(0, I_k): x = T(Φ(z)), T the wrapper's map from the unit cube.

    States are latent points z (rows); :meth:`items` gives the x the evaluator runs.
    """

    finite = False

    def __init__(self, wrapper: InitialConditionWrapper) -> None:
        dim = getattr(wrapper, "latent_dim", None)
        if dim is None:
            raise EstimationError(
                f"{type(wrapper).__name__} has no map from the unit cube to P_X (latent_dim); the cross-entropy "
                "and splitting methods run on it only through an outcome pool"
            )
        self.dim = int(dim)
        self._to_x = wrapper.initial_conditions_from_uniform

    def sample_p(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` states from P_X: z ~ N(0, I)."""
        return rng.standard_normal((n, self.dim))

    def features(self, states: np.ndarray) -> np.ndarray:
        return np.atleast_2d(states)

    def items(self, states: np.ndarray) -> np.ndarray:
        """The x of each state (Φ keeps u inside [0, 1]; the map clips to the boxes)."""
        return np.asarray(self._to_x(special.ndtr(np.atleast_2d(states))), dtype=np.float64)

    def sample_q(self, g: GaussianMixture, n: int, rng: np.random.Generator) -> np.ndarray:
        return g.sample(n, rng)

    def log_ratio(self, g: GaussianMixture, states: np.ndarray) -> np.ndarray:
        """Log q(z) / p(z) = log g(z) - log φ(z), exact."""
        return g.logpdf(states) - _log_phi(states)

    def propose(self, states: np.ndarray, rng: np.random.Generator, step: float) -> tuple[np.ndarray, np.ndarray]:
        """PCN proposals z' = √(1 - s²) z + s ξ (s = ``step`` in (0, 1]); log acceptance corrections (0: reversible)."""
        s = float(np.clip(step, 1e-3, 1.0))
        z = np.atleast_2d(states)
        return np.sqrt(1.0 - s * s) * z + s * rng.standard_normal(z.shape), np.zeros(len(z))


class FiniteSpace:
    """A finite P_X, uniform over N items with feature rows (an outcome pool's x), Gaussianised by rank.

    States are item indices; :meth:`items` hands them to the evaluator unchanged.

    Args:
        features: (N, d) one row per item (e.g. ``pool.x``).
        neighbours: The largest k of the kernel's nearest-neighbour graph (a move with ``step`` s uses
            the s · ``neighbours`` nearest).

    """

    finite = True

    def __init__(self, features: np.ndarray, neighbours: int = 64) -> None:
        x = np.atleast_2d(np.asarray(features, dtype=np.float64))
        n = len(x)
        if n < neighbours + 2:
            raise EstimationError(f"a finite P_X needs at least {neighbours + 2} items, got {n}")
        ranks = stats.rankdata(x, axis=0, method="ordinal") - 1
        self.z = special.ndtri((ranks + 0.5) / n)
        self.dim = x.shape[1]
        self.size = n
        self.neighbours = int(neighbours)
        self._graph: np.ndarray | None = None
        self._cache: tuple[GaussianMixture, np.ndarray, np.ndarray] | None = None
        """The last mixture's (g, log q, q) over the items: held, so a new mixture never passes for it."""

    @property
    def graph(self) -> np.ndarray:
        """(N, k) each item's k nearest other items in z (built on first use)."""
        if self._graph is None:
            from scipy.spatial import cKDTree

            _, idx = cKDTree(self.z).query(self.z, k=self.neighbours + 1)
            self._graph = np.asarray(idx[:, 1:], dtype=np.int32)
        return self._graph

    def sample_p(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.integers(self.size, size=n)

    def features(self, states: np.ndarray) -> np.ndarray:
        return self.z[np.asarray(states, dtype=np.int64)]

    def items(self, states: np.ndarray) -> np.ndarray:
        return np.asarray(states, dtype=np.int64)

    def _log_q(self, g: GaussianMixture) -> tuple[np.ndarray, np.ndarray]:
        # Keyed by the mixture itself, not its id(): a freed mixture's id is reused by the next one, whose
        # draws then came from the previous mixture's q, depending on memory (the results changed run to run).
        if self._cache is None or self._cache[0] is not g:
            logits = g.logpdf(self.z) - _log_phi(self.z)
            log_q = logits - special.logsumexp(logits)
            self._cache = (g, log_q, np.exp(log_q))
        return self._cache[1], self._cache[2]

    def sample_q(self, g: GaussianMixture, n: int, rng: np.random.Generator) -> np.ndarray:
        _, q = self._log_q(g)
        return rng.choice(self.size, size=n, p=q / q.sum())

    def log_ratio(self, g: GaussianMixture, states: np.ndarray) -> np.ndarray:
        """Log q_i / p_i = log q_i + log N, exact (q normalised over all N items)."""
        log_q, _ = self._log_q(g)
        return log_q[np.asarray(states, dtype=np.int64)] + np.log(self.size)

    def propose(self, states: np.ndarray, rng: np.random.Generator, step: float) -> tuple[np.ndarray, np.ndarray]:
        """One of each item's k nearest at random (k = ``step`` · neighbours, ≥ 2); log correction 0 if mutual."""
        k = int(np.clip(round(float(step) * self.neighbours), 2, self.neighbours))
        i = np.asarray(states, dtype=np.int64)
        j = self.graph[i, rng.integers(k, size=len(i))].astype(np.int64)
        mutual = np.any(self.graph[j, :k] == i[:, None], axis=1)
        return j, np.where(mutual, 0.0, -np.inf)


def seam_space(seam: Seam) -> LatentSpace | FiniteSpace:
    """The space a peer method moves in: the seam's ``space``, else the :class:`LatentSpace` of its live wrapper."""
    if isinstance(seam.space, (LatentSpace, FiniteSpace)):
        return seam.space
    if seam.space is not None:
        raise EstimationError(f"the peer methods move in a LatentSpace or a FiniteSpace, got {seam.space!r}")
    if seam.wrapper is None:
        raise EstimationError("the peer methods move in P_X: the seam needs space (a FiniteSpace) or a live wrapper")
    return LatentSpace(seam.wrapper)
