"""The base every advgym domain implements: controllable initial conditions x and a failure flag C.

An :class:`InitialConditionWrapper` turns an ordinary Gymnasium env into an evaluation domain in the
sense of Uesato et al. (2019), Section 2: every episode starts from an explicit initial condition
``x`` (drawn from the domain's distribution ``P_X`` unless given) and reports whether it ended in a
catastrophic failure ``C``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from advgym.wrappers.config import shown
from advgym.wrappers.features import FeatureMap, IdentityFeatures
from gymnasium import spaces

ALLOWED_RESET_OPTIONS = frozenset({"initial_condition"})
_P_X_STREAM = 0x1C
"""Mixed into the reset seed for the P_X draw, so x never shares a stream with the env's own ``np_random``."""


class InitialConditionWrapper(gym.Wrapper):
    """Base wrapper exposing controllable initial conditions and a failure indicator.

    Subclasses set :attr:`initial_condition_space` and :attr:`initial_condition_names` in their
    constructor and implement :meth:`sample_initial_conditions`, :meth:`_reset_to` and
    :meth:`_is_failure`.

    * ``reset(seed=s, options={"initial_condition": x})`` starts the episode at exactly ``x``;
      without an x, one is drawn from ``P_X`` with the wrapper's own seeded generator.
    * :meth:`set_next_initial_condition` does the same for the next reset: SB3's VecEnv
      auto-reset calls ``reset()`` with no options (SB3 issue #1790).
    * ``info["initial_condition"]`` (the episode's x) is present at reset and on every step;
      ``info["failure"]`` (bool) on every step. A failure terminates the episode; a time-limit
      truncation is never a failure.
    * ``info["robustness"]`` (float), where the domain defines one (:meth:`_robustness`): how far
      the current state is from a failure, ≤ 0 at a failure, larger = farther from failing. An
      episode's robustness is the least over its steps (:func:`advgym.engine.episode.run_episode`).
    * :attr:`latent_dim` and :meth:`initial_conditions_from_uniform`, where the domain defines them:
      a map from the unit cube to x that carries the uniform law to ``P_X``, for the methods that
      move x continuously (cross-entropy importance sampling, multilevel splitting).
    * :meth:`harder_starts`, where the domain defines them: configurations whose P_X is this one's made
      harder, from which continuation data run the policy under test itself (:mod:`advgym.data.continuation`).
    """

    initial_condition_space: spaces.Box
    initial_condition_names: tuple[str, ...]
    initial_condition_units: tuple[str, ...] = ()
    """The unit of each component of x (``"m"``, ``"m/s"``, ``""`` for none), for reports; empty: not stated."""
    costly_draws: bool = False
    """True where a P_X draw runs the env's own reset (the stock highway domains, up to 0.2 s a draw): reports
    then make fewer draws for what they only show (:data:`advgym.report.failure_modes.COSTLY_DRAW_SAMPLES`); estimators
    draw what their statistics need either way."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._next_initial_condition: np.ndarray | None = None
        self._initial_condition: np.ndarray | None = None
        self._x_rng: np.random.Generator | None = None

    # -- what a domain implements ---------------------------------------------------------------
    def sample_initial_conditions(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Draw ``n`` i.i.d. initial conditions from ``P_X``; returns shape ``(n, d)``."""
        raise NotImplementedError

    def sample_components(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Draw as :meth:`sample_initial_conditions` does, with each x's mixture component of ``P_X``.

        The same ``rng`` gives the same x; the names are an object array of shape ``(n,)``. A
        ``P_X`` that is not a mixture has one component, ``"P_X"``; mixtures override this.
        """
        return self.sample_initial_conditions(n, rng), np.full(n, "P_X", dtype=object)

    def component_of(self, initial_conditions: np.ndarray) -> np.ndarray:
        """The component of ``P_X`` most likely to have drawn each x: names as :meth:`sample_components` gives them.

        ``initial_conditions`` has shape ``(n, d)``; returns an object array of shape ``(n,)``. So the
        component of an x met anywhere (a proposal, a training failure) is known without its draw.
        A ``P_X`` that is not a mixture has one component, ``"P_X"``; mixtures override this.
        """
        return np.full(len(np.atleast_2d(initial_conditions)), "P_X", dtype=object)

    def _reset_to(self, initial_condition: np.ndarray, seed: int | None) -> tuple[Any, dict]:
        """Reset the inner env with ``seed`` and put it exactly at ``initial_condition``."""
        raise NotImplementedError

    def _is_failure(self, obs: Any, terminated: bool, truncated: bool, info: dict) -> bool:
        """Whether the step that produced ``(obs, terminated, truncated, info)`` is a catastrophe."""
        raise NotImplementedError

    def config(self) -> dict[str, Any]:
        """The wrapper's configuration as JSON-able values (recorded in datasets and reports)."""
        return {}

    def avf_feature_map(self) -> FeatureMap:
        """What the AVF learns from: x itself, unless the domain declares a map (:mod:`advgym.wrappers.features`)."""
        return IdentityFeatures(self.initial_condition_names)

    def harder_starts(self) -> tuple[dict[str, Any], ...]:
        """Configuration changes that make P_X harder (wider) and nothing else; () where the domain defines none.

        Each is merged into the env's ``gym.make`` keyword arguments. The policy under test, noise-free, fails
        there more often than on P_X in the way it fails on P_X's harder draws, so continuation data learn its
        own f(x) from those episodes (θ = the agent under test), where exploration noise may make it fail in
        another way altogether.
        """
        return ()

    def _robustness(self, obs: Any, info: dict) -> float | None:
        """How far the state just reached is from a failure (≤ 0 at one); None: the domain defines none."""
        return None

    latent_dim: int | None = None
    """Dimension k of the unit cube :meth:`initial_conditions_from_uniform` maps from; None: no such map."""

    def initial_conditions_from_uniform(self, u: np.ndarray) -> np.ndarray:
        """Map ``u`` of shape ``(n, latent_dim)``, uniform on [0, 1)^k, to x of shape ``(n, d)`` distributed as ``P_X``.

        Not the stream :meth:`sample_initial_conditions` draws (that one is fixed for pools); the
        same law. Domains whose ``P_X`` has no such closed form (highway's scenes, drawn by
        rejection) do not define it.
        """
        raise NotImplementedError(
            f"{type(self).__name__} has no map from the unit cube to P_X; "
            "methods that move x continuously run on it only through a finite P_X (an outcome pool)"
        )

    # -- the contract ---------------------------------------------------------------------------
    @property
    def initial_condition(self) -> np.ndarray | None:
        """The x of the current episode (None before the first reset)."""
        return None if self._initial_condition is None else self._initial_condition.copy()

    def validate_initial_condition(self, initial_condition: Sequence[float] | np.ndarray) -> np.ndarray:
        """Return ``initial_condition`` as a float64 vector, or raise ``ValueError`` naming the problem."""
        names = self.initial_condition_names
        try:
            x = np.asarray(initial_condition, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(
                f"initial_condition must be a vector of {len(names)} floats, got {shown(initial_condition)}"
            ) from e
        if x.shape != (len(names),):
            raise ValueError(
                f"initial_condition has shape {x.shape}, expected ({len(names)},) for {type(self).__name__} "
                f"with components {names}"
            )
        low, high = self.initial_condition_space.low, self.initial_condition_space.high
        for i, name in enumerate(names):
            if not np.isfinite(x[i]):
                raise ValueError(f"initial_condition component {name!r} (index {i}) is {x[i]}, expected a finite value")
            if not (low[i] <= x[i] <= high[i]):
                raise ValueError(
                    f"initial_condition component {name!r} (index {i}) = {x[i]:.6g} lies outside "
                    f"[{low[i]:.6g}, {high[i]:.6g}]"
                )
        return x

    def set_next_initial_condition(self, initial_condition: Sequence[float] | np.ndarray | None) -> None:
        """Use ``initial_condition`` for the next reset (survives VecEnv auto-reset); None clears it."""
        self._next_initial_condition = (
            None if initial_condition is None else self.validate_initial_condition(initial_condition)
        )

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset to ``options["initial_condition"]``, the x set for the next reset, or a draw from P_X."""
        options = dict(options or {})
        unknown = set(options) - ALLOWED_RESET_OPTIONS
        if unknown:
            raise ValueError(
                f"unknown reset option(s) {sorted(unknown)} for {type(self).__name__}; "
                f"the only option is 'initial_condition'"
            )
        if seed is not None or self._x_rng is None:
            self._x_rng = np.random.default_rng(None if seed is None else [seed, _P_X_STREAM])
        if options.get("initial_condition") is not None:
            x = self.validate_initial_condition(options["initial_condition"])
        elif self._next_initial_condition is not None:
            x = self._next_initial_condition
        else:
            x = self.validate_initial_condition(self.sample_initial_conditions(1, self._x_rng)[0])
        self._next_initial_condition = None
        self._initial_condition = x
        obs, info = self._reset_to(x.copy(), seed)
        info = dict(info)
        info["initial_condition"] = x.copy()
        info["failure"] = False
        robustness = self._robustness(obs, info)
        if robustness is not None:
            info["robustness"] = float(robustness)
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the inner env; add ``info["failure"]`` and ``info["initial_condition"]``."""
        if self._initial_condition is None:
            raise gym.error.ResetNeeded("Cannot call step() before reset()")
        obs, reward, terminated, truncated, info = self.env.step(action)
        failure = bool(self._is_failure(obs, bool(terminated), bool(truncated), info))
        info = dict(info)
        info["failure"] = failure
        info["initial_condition"] = self._initial_condition.copy()
        robustness = self._robustness(obs, info)
        if robustness is not None:
            # A domain whose margin is a proxy (highway's gap) may not reach 0 at the failure itself.
            info["robustness"] = min(float(robustness), 0.0) if failure else float(robustness)
        return obs, reward, bool(terminated) or failure, bool(truncated) and not failure, info


def check_int(name: str, value: Any, minimum: int = 1, unit: str = "") -> None:
    """Raise a one-line ``ValueError`` unless ``value`` is an integer >= ``minimum`` (a constructor check)."""
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < minimum:
        what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise ValueError(f"{name} must be {what}{f' ({unit})' if unit else ''}, got {shown(value)}")


def check_fraction(name: str, value: Any) -> None:
    """Raise a one-line ``ValueError`` unless ``value`` is a number in [0, 1]."""
    if not isinstance(value, (int, float, np.floating)) or isinstance(value, bool) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {shown(value)}")


def box_mixture_components(
    rng: np.random.Generator,
    n: int,
    nominal_low: np.ndarray,
    nominal_high: np.ndarray,
    wide_low: np.ndarray,
    wide_high: np.ndarray,
    hard_fraction: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``n`` points from a mixture of two uniform boxes, and the box each came from.

    Nominal (``"nominal"``) w.p. ``1 - hard_fraction``, else wide (``"hard"``).
    """
    hard = rng.random(n) < hard_fraction
    nominal = rng.uniform(nominal_low, nominal_high, size=(n, len(nominal_low)))
    wide = rng.uniform(wide_low, wide_high, size=(n, len(wide_low)))
    return np.where(hard[:, None], wide, nominal), np.where(hard, "hard", "nominal").astype(object)


def box_mixture_component_of(
    x: np.ndarray,
    nominal_low: np.ndarray,
    nominal_high: np.ndarray,
    wide_low: np.ndarray,
    wide_high: np.ndarray,
    hard_fraction: float,
) -> np.ndarray:
    """The box of :func:`box_mixture_components` more likely to have drawn each x (``"nominal"`` or ``"hard"``).

    Outside the nominal box only the wide box can have drawn x. Inside it, Bayes' rule with the two
    uniform densities gives P(hard | x) = h / V_w / (h / V_w + (1 - h) / V_n) (V: the boxes' volumes,
    h: ``hard_fraction``), the same at every such x; so either every x in the nominal box is
    ``"nominal"`` or, when that posterior exceeds 1/2, none is. For CartPole's defaults it is 2.5e-5.
    """
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    inside = np.all((x >= nominal_low) & (x <= nominal_high), axis=1)
    log_ratio = float(np.sum(np.log(nominal_high - nominal_low)) - np.sum(np.log(wide_high - wide_low)))
    # P(hard | x in the nominal box) > 1/2  ⇔  h V_n > (1 - h) V_w.
    hard_inside = hard_fraction >= 1.0 or (
        hard_fraction > 0.0 and np.log(hard_fraction) + log_ratio > np.log1p(-hard_fraction)
    )
    return np.where(inside & (not hard_inside), "nominal", "hard").astype(object)


def box_mixture_from_uniform(
    u: np.ndarray,
    nominal_low: np.ndarray,
    nominal_high: np.ndarray,
    wide_low: np.ndarray,
    wide_high: np.ndarray,
    hard_fraction: float,
) -> np.ndarray:
    """The law of :func:`box_mixture_components` as a map of ``u``, uniform on [0, 1)^(d + 1).

    ``u[:, 0] < hard_fraction`` picks the wide box, and ``u[:, 1:]`` is the point of the chosen box
    (scaled to it), so a uniform ``u`` gives x distributed as the mixture.
    """
    u = np.atleast_2d(np.asarray(u, dtype=np.float64))
    d = len(nominal_low)
    if u.shape[1] != d + 1:
        raise ValueError(f"u has shape {u.shape}, expected (n, {d + 1}) (one coordinate for the box, {d} for x)")
    hard = u[:, 0] < hard_fraction
    low = np.where(hard[:, None], wide_low, nominal_low)
    high = np.where(hard[:, None], wide_high, nominal_high)
    return np.clip(low + u[:, 1:] * (high - low), low, high)
