"""A one-step domain whose failure probability f*(x) is known exactly: the test bed for the statistics.

Every real domain hides f*(x) = P(C = 1 | x) behind a simulator, so nothing can check an estimator
or an adversary against the truth there. :class:`SyntheticScenario` makes f* a formula: an episode
is a single step from ``x``, which fails with probability ``f*(x)`` (a sharp logistic bump), with
the coin flipped by the generator the episode seed fixes. So ``p = E_{P_X}[f*]`` is an integral,
computed by :meth:`SyntheticScenario.true_failure_probability`, and the failure probability of the
best of ``n`` candidates, the quantity the AVF adversary's cost depends on, is one more integral
(:meth:`SyntheticScenario.argmax_failure_probability`).

The action picks the agent: an agent that always takes action ``a`` fails with probability
``action_scales[a] * f*(x)``, so :class:`ConstantActionPolicy` agents have different known
failure probabilities (for model selection).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from advgym.wrappers.base import InitialConditionWrapper
from advgym.wrappers.config import check_arguments, shown
from gymnasium import spaces
from scipy import integrate, special

# The bump must fit inside the unit box with this many logistic widths to spare, so the mass
# outside the box, which the exact formulas below leave out, is below exp(-40) ≈ 4e-18 of the peak.
_TAIL_WIDTHS = 40.0


def _logistic(z: np.ndarray | float) -> np.ndarray:
    return np.asarray(special.expit(z), dtype=np.float64)


class _OneStepEnv(gym.Env):
    """The raw env: the observation is x; the single step fails with probability scale[a]·f*(x)."""

    def __init__(self, scenario: SyntheticScenario) -> None:
        self.metadata = {"render_modes": []}
        self._scenario = scenario
        d = scenario.dim
        self.observation_space = spaces.Box(0.0, 1.0, shape=(d,), dtype=np.float64)
        self.action_space = spaces.Discrete(len(scenario.action_scales))
        self.x = np.zeros(d)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        return self.x.copy(), {}

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        u = float(self.np_random.random())
        failed = bool(u < self._scenario.failure_probability(self.x, int(action)))
        info = {"synthetic_failure": failed, "synthetic_margin": self._scenario.margin(self.x, u, int(action))}
        # The episode is over either way (terminated, not truncated: there is nothing left to bootstrap).
        return self.x.copy(), -1.0 if failed else 0.0, True, False, info


class SyntheticScenario(InitialConditionWrapper):
    """One-step episodes with an analytic failure probability; id ``advgym/Synthetic-v0``.

    x is uniform on the unit box [0, 1]^dim (P_X). Only the first ``min(dim, 2)`` components
    matter: with r the distance of those components from ``center``,
    ``f*(x) = 1 / (1 + exp((r - radius) / width))``, a disc of radius ``radius`` where failure is
    near certain, with logistic edges of width ``width``. The defaults give ``p ≈ 1.0e-3``.
    The episode's single step fails with probability ``action_scales[a] * f*(x)`` for action
    ``a``; the observation is x itself and the reward is -1 on failure, 0 otherwise.

    ``centers`` (a list of points, instead of ``center``) plants several such discs, disjoint with
    40 widths to spare, and f* is the sum of their bumps: failure modes with a known share of p each
    (``true_failure_probability``; ``argmax_failure_probability`` is for one disc only).

    Robustness (``info["robustness"]``, :meth:`margin`): exact. The step fails when its coin
    ``u < s · σ(z)`` (``s = action_scales[a]``, ``z = (radius - r) / width``), that is when
    ``logit(u / s) + (r - radius) / width < 0``; that sum is the robustness, in logistic widths
    (``u / s`` capped below 1, where failure is impossible). So C = 1 exactly when it is < 0, and
    its deterministic part is the distance to the disc's edge. With several discs r is the
    distance to the nearest centre (exact while they are 40 widths apart). ``latent_dim`` is
    ``dim``: P_X is the uniform law itself.

    ``near`` names two components of P_X for the stratified estimator
    (:class:`~advgym.estimation.stratified.AdaptiveAVFEstimator`): ``sample_components`` labels an x ``"near"``
    when its first ``min(dim, 2)`` components lie within ``near`` of a disc's center (a box of
    half-width ``near``, clipped to the unit box) and ``"far"`` otherwise. P_X stays uniform (the
    components partition the box: P_X = |N| U_N + (1 - |N|) U_F), so p and every draw are as without
    it; None (the default): one component, ``"P_X"``.

    Example:
        >>> import gymnasium as gym, advgym
        >>> env = gym.make("advgym/Synthetic-v0")
        >>> true_p = env.get_wrapper_attr("true_failure_probability")
        >>> round(true_p() * 1e3, 2)
        1.02

    """

    def __init__(
        self,
        dim: int = 2,
        center: Sequence[float] | None = None,
        radius: float = 0.0165,
        width: float = 0.004,
        action_scales: Sequence[float] = (1.0, 0.5, 0.25, 0.1),
        render_mode: str | None = None,
        centers: Sequence[Sequence[float]] | None = None,
        near: float | None = None,
    ) -> None:
        check_arguments(SyntheticScenario.__init__, locals(), "advgym/Synthetic-v0")  # a bool is not a number
        if not isinstance(dim, int) or dim < 1:
            raise ValueError(f"dim must be a positive integer, got {shown(dim)}")
        k = min(dim, 2)
        if centers is not None and center is not None:
            raise ValueError("give center (one disc) or centers (several), not both")
        points = [center] if centers is None else list(centers)
        if not points:
            raise ValueError("centers must name at least one point")
        all_centers = np.array([np.full(k, 0.5) if c is None else np.asarray(c, dtype=np.float64) for c in points])
        if all_centers.shape != (len(points), k):
            raise ValueError(
                f"each center must have {k} components (the bump lives on the first {k}), got {shown(points)}"
            )
        if not (radius > 0.0 and width > 0.0):
            raise ValueError(f"radius and width must be positive, got radius={shown(radius)}, width={shown(width)}")
        edge = float(np.min(np.minimum(all_centers, 1.0 - all_centers)))
        if edge < radius + _TAIL_WIDTHS * width:
            raise ValueError(
                f"the bump (center {all_centers.tolist()}, radius {radius}, width {width}) must lie inside the unit "
                f"box with {_TAIL_WIDTHS:.0f} widths to spare (distance to the nearest edge is {edge:.4g}); "
                "move the center inwards or shrink radius/width"
            )
        apart = [np.linalg.norm(a - b) for i, a in enumerate(all_centers) for b in all_centers[i + 1 :]]
        if apart and min(apart) < 2 * (radius + _TAIL_WIDTHS * width):
            raise ValueError(
                f"the discs at {all_centers.tolist()} must be {2 * (radius + _TAIL_WIDTHS * width):.4g} apart "
                f"(two radii and {_TAIL_WIDTHS:.0f} widths each), the closest are {min(apart):.4g}"
            )
        if near is not None and (
            isinstance(near, bool) or not isinstance(near, (int, float)) or not 0.0 < near < np.inf
        ):
            raise ValueError(
                f"near must be a positive number (the half-width of the box around each center), got {shown(near)}"
            )
        center_arr = all_centers[0]
        scales = np.asarray(action_scales, dtype=np.float64)
        if scales.ndim != 1 or len(scales) == 0 or np.any(scales < 0.0) or np.any(scales > 1.0):
            raise ValueError(f"action_scales must be a non-empty list of numbers in [0, 1], got {shown(action_scales)}")
        self.dim = dim
        self.center = center_arr
        self.centers = all_centers
        self.radius = float(radius)
        self.width = float(width)
        self.action_scales = tuple(float(s) for s in scales)
        self.near = None if near is None else float(near)
        self._edge = edge
        super().__init__(_OneStepEnv(self))
        self.initial_condition_space = spaces.Box(0.0, 1.0, shape=(dim,), dtype=np.float64)
        self.initial_condition_names = tuple(f"x{i}" for i in range(dim))
        self.initial_condition_units = ("",) * dim

    def config(self) -> dict[str, Any]:
        where = {"center": self.center.tolist()} if len(self.centers) == 1 else {"centers": self.centers.tolist()}
        return {
            "dim": self.dim,
            **where,
            "radius": self.radius,
            "width": self.width,
            "action_scales": list(self.action_scales),
            **({} if self.near is None else {"near": self.near}),
        }

    def sample_initial_conditions(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.random((n, self.dim))

    def sample_components(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        x = self.sample_initial_conditions(n, rng)
        return x, self.component_of(x)

    def component_of(self, initial_conditions: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(initial_conditions, dtype=np.float64))
        if self.near is None:
            return super().component_of(x)
        k = self.centers.shape[1]
        inside = np.any(np.all(np.abs(x[:, None, :k] - self.centers[None]) <= self.near, axis=2), axis=1)
        return np.where(inside, "near", "far").astype(object)

    @property
    def latent_dim(self) -> int:  # type: ignore[override]
        return self.dim

    def initial_conditions_from_uniform(self, u: np.ndarray) -> np.ndarray:
        u = np.atleast_2d(np.asarray(u, dtype=np.float64))
        if u.shape[1] != self.dim:
            raise ValueError(f"u has shape {u.shape}, expected (n, {self.dim})")
        return np.clip(u, 0.0, 1.0)

    def margin(self, x: np.ndarray, u: float, action: int = 0) -> float:
        """The robustness of the step from ``x`` whose coin is ``u``: ``logit(u / s) + (r - radius) / width``."""
        x = np.asarray(x, dtype=np.float64)
        k = self.centers.shape[1]
        r = float(np.min(np.linalg.norm(x[:k][None, :] - self.centers, axis=1)))
        scale = self._scale(action)
        ratio = min(u / scale, 1.0 - 2.0**-53) if scale > 0.0 else 1.0 - 2.0**-53
        return float(special.logit(ratio) + (r - self.radius) / self.width)

    def _robustness(self, obs: Any, info: dict) -> float | None:
        return info.get("synthetic_margin")

    def _reset_to(self, initial_condition: np.ndarray, seed: int | None) -> tuple[Any, dict]:
        inner = self.env.unwrapped
        assert isinstance(inner, _OneStepEnv)
        inner.x = initial_condition.copy()
        return self.env.reset(seed=seed)

    def _is_failure(self, obs: Any, terminated: bool, truncated: bool, info: dict) -> bool:
        return bool(info["synthetic_failure"])

    # -- the truth ------------------------------------------------------------------------------
    def _scale(self, action: int) -> float:
        if not (isinstance(action, (int, np.integer)) and 0 <= action < len(self.action_scales)):
            raise ValueError(f"action must be an integer in [0, {len(self.action_scales)}), got {action!r}")
        return self.action_scales[int(action)]

    def failure_probability(self, x: np.ndarray | Sequence[float], action: int = 0) -> np.ndarray:
        """f*(x) for the agent that takes ``action``: shape ``(n,)`` for x of shape ``(n, dim)``, else ``()``."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape[-1:] != (self.dim,):
            raise ValueError(f"x must have shape (n, {self.dim}) or ({self.dim},), got {x.shape}")
        total = np.zeros(x.shape[:-1])
        for center in self.centers:  # disjoint discs with 40 widths to spare: the sum stays ≤ 1 + 1e-17
            offset = x[..., : len(center)] - center
            r = np.sqrt(np.einsum("...i,...i->...", offset, offset))
            total = total + _logistic((self.radius - r) / self.width)
        return self._scale(action) * np.minimum(total, 1.0)

    def _ball_measure(self, t: float) -> float:
        """P_X(r ≤ t) for t inside the box: the length 2t (1-D) or the area πt² (2-D)."""
        return 2.0 * t if len(self.center) == 1 else float(np.pi * t * t)

    def _expected_profile(self, n_candidates: int) -> float:
        """E[b(R)] where R is the smallest distance among ``n_candidates`` draws from P_X.

        Integration by parts: E[b(R)] = ∫ -b'(t) P(R ≤ t) dt with P(R ≤ t) = 1 - (1 - A(t))^n and
        -b'(t) = σ(z)(1 - σ(z)) / width, z = (radius - t) / width. Up to the nearest edge A(t) is
        the ball measure; beyond it the integrand is below exp(-40) (checked in the constructor).
        """

        def integrand(t: float) -> float:
            s = float(_logistic((self.radius - t) / self.width))
            return s * (1.0 - s) / self.width * -np.expm1(n_candidates * np.log1p(-self._ball_measure(t)))

        points = [self.radius + k * self.width for k in (-5, 0, 5)]
        total, _ = integrate.quad(
            integrand, 0.0, self._edge, points=[p for p in points if 0 < p < self._edge], limit=200
        )
        # b(0) < 1, so the atom at t = 0 (P(R ≤ 0) = 0) contributes nothing; the boundary term is b(edge) ≈ 0.
        return float(total)

    def true_failure_probability(self, action: int = 0) -> float:
        """P = E_{P_X}[f*(x)] for the agent that takes ``action``, by exact 1-D integration (each disc alike)."""
        return self._scale(action) * len(self.centers) * self._expected_profile(1)

    def argmax_failure_probability(self, n_candidates: int, action: int = 0) -> float:
        """E[f*(x̂)] where x̂ maximises f* over ``n_candidates`` i.i.d. draws from P_X (Algorithm 2, f = f*).

        The oracle AVF adversary runs x̂, so its episodes to the first failure are geometric with
        mean ``1 / argmax_failure_probability(n)``.
        """
        if not isinstance(n_candidates, (int, np.integer)) or n_candidates < 1:
            raise ValueError(f"n_candidates must be a positive integer, got {n_candidates!r}")
        if len(self.centers) > 1:
            raise ValueError("argmax_failure_probability is computed for one disc; this scenario has several centers")
        return self._scale(action) * self._expected_profile(int(n_candidates))


class ConstantActionPolicy:
    """An agent for :class:`SyntheticScenario` that always takes ``action`` (picklable, so workers can run it)."""

    def __init__(self, action: int) -> None:
        self.action = int(action)

    def __call__(self, obs: Any) -> int:
        return self.action

    def __repr__(self) -> str:
        return f"ConstantActionPolicy({self.action})"


def make_synthetic(
    dim: int = 2,
    center: Sequence[float] | None = None,
    radius: float = 0.0165,
    width: float = 0.004,
    action_scales: Sequence[float] = (1.0, 0.5, 0.25, 0.1),
    render_mode: str | None = None,
    centers: Sequence[Sequence[float]] | None = None,
    near: float | None = None,
) -> gym.Env:
    """Entry point of ``advgym/Synthetic-v0``."""
    return SyntheticScenario(
        dim=dim,
        center=center,
        radius=radius,
        width=width,
        action_scales=action_scales,
        render_mode=render_mode,
        centers=centers,
        near=near,
    )
