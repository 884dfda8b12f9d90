"""Outcome pools: N episodes of one agent from x ~ P_X, stored once and replayed by lookup.

A pool is a directory::

    meta.json              env id, agent (policy file, its sha256, run directory, θ progress,
                           training timesteps), pool seed, block size, x dtype, versions
    block-000000.npz ...   one block of ``block_size`` consecutive episodes: index, x, seed,
                           failure, episode_return, length, wall_time_s, and (optional)
                           robustness (np.load(..., allow_pickle=False))

Block ``b`` holds episodes ``b * block_size ... (b + 1) * block_size - 1``. Its initial conditions
are ``sample_initial_conditions(block_size, np.random.default_rng([seed, 7, b]))`` rounded to
float32 (the stored x *is* what ran: episodes are run from the rounded values) and its episode
seeds are ``advgym.engine.episode.episode_seeds(seed, block_size, start=b * block_size)``. So a pool is a
prefix of one fixed sequence per (env, seed): building it again, in any number of processes, in
any order, or longer, gives the same episodes, and a build that stops loses at most the blocks in
progress. Under the benchmark, P_X is *defined* as uniform over the pool, so p = the pool's failure
fraction exactly.

A pool is the library's seam (:mod:`advgym.engine.sampling`) with lookups for episodes: items are entry
indices, ``OutcomePool.sample`` draws them uniformly (P_X), ``OutcomePool.evaluate`` answers each
with its stored outcome and ``OutcomePool.scorer`` reads a precomputed AVF score per entry
(``OutcomePool.component_sampler``: the draws with their P_X components, for stratification). A search
uses ``OutcomePool.search_seam()``: an entry's stored outcome never changes, so each is handed out
at most once per search (the analogue of the fresh randomness of every live episode).
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from advgym.wrappers import EnvSource, UntrustedCodeError

from advgym.common.paths import resolved_inside
from advgym.data.dataset import atomic_write_bytes, atomic_write_json
from advgym.engine.envs import EnvSpec
from advgym.engine.episode import episode_seeds
from harness.agents import REPO

FORMAT = "advgym-outcome-pool"
FORMAT_VERSION = 1
META_FILE = "meta.json"
BLOCK_GLOB = "block-*.npz"
X_STREAM = 7  # x of block b: np.random.default_rng([seed, X_STREAM, b])
_ARRAYS = {
    "index": np.int64,
    "x": np.float32,
    "seed": np.int64,
    "failure": np.bool_,
    "episode_return": np.float32,
    "length": np.int32,
}
_OPTIONAL = {"robustness": np.float64}
"""Columns a block may lack (pools built before the domain reported them); a pool has one only if all its blocks do."""


def block_path(directory: Path, block: int) -> Path:
    return directory / f"block-{block:06d}.npz"


def to_float32_inside(x: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Round x to float32, stepping any value that rounding pushed outside [low, high] back inside."""
    x32 = np.asarray(x, dtype=np.float32)
    low_b, high_b = np.broadcast_to(low, x32.shape), np.broadcast_to(high, x32.shape)
    above, below = x32.astype(np.float64) > high_b, x32.astype(np.float64) < low_b
    x32[above] = np.nextafter(x32[above], np.float32(-np.inf))
    x32[below] = np.nextafter(x32[below], np.float32(np.inf))
    return x32


def block_inputs(wrapper: Any, seed: int, block: int, block_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(x as float32, episode seeds) of block ``block`` of the pool with master ``seed``."""
    x, _ = block_components(wrapper, seed, block, block_size)
    return x, episode_seeds(seed, block_size, start=block * block_size)


def block_components(wrapper: Any, seed: int, block: int, block_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(x as float32, the P_X component of each x) of block ``block`` (``wrapper.sample_components``)."""
    rng = np.random.default_rng([seed, X_STREAM, block])
    x, kinds = wrapper.sample_components(block_size, rng)
    space = wrapper.initial_condition_space
    return to_float32_inside(x, space.low, space.high), kinds


def write_block(directory: Path, block: int, arrays: dict[str, np.ndarray], wall_time_s: float) -> None:
    """Write one finished block atomically (compressed npz)."""
    data: dict[str, Any] = {k: np.asarray(arrays[k], dtype=t) for k, t in _ARRAYS.items()}
    data.update({k: np.asarray(arrays[k], dtype=t) for k, t in _OPTIONAL.items() if arrays.get(k) is not None})
    data["wall_time_s"] = np.asarray(wall_time_s, dtype=np.float64)
    atomic_write_bytes(block_path(directory, block), lambda f: np.savez_compressed(f, allow_pickle=False, **data))


def done_blocks(directory: Path) -> set[int]:
    """Indices of the blocks already on disk."""
    return {int(p.stem.split("-")[1]) for p in directory.glob(BLOCK_GLOB)}


def read_meta(directory: Path) -> dict[str, Any]:
    path = Path(directory) / META_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; build the pool with benchmarks/build_pool.py")
    meta = json.loads(path.read_text())
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: not an outcome pool of format version {FORMAT_VERSION}")
    return dict(meta)


def pool_env_spec(directory: Path | None, meta: dict[str, Any], kwargs_key: str = "env_kwargs") -> EnvSpec:
    """The env a pool ran in, as its meta.json names it (a data file: no module:id, no entry_point, see EnvSource).

    ``kwargs_key``: ``"env_kwargs"`` (what the builder passed to ``gym.make``) or ``"env_config"`` (the wrapper's full
    configuration).
    """
    where = META_FILE if directory is None else Path(directory) / META_FILE
    return EnvSpec(env_id=meta["env_id"], kwargs=dict(meta.get(kwargs_key) or {}),
                   source=EnvSource(env_id=f"{where}: env_id", env_config=f"{where}: {kwargs_key}"))  # fmt: skip


class PoolFileError(ValueError):
    """A pool's meta.json names a file it may not: its policy outside the repository."""


REFUSED = (PoolFileError, UntrustedCodeError)
"""What a pool's meta.json is refused with: a script's :func:`refused_in_one_line`."""


def refused_in_one_line(main: Callable[[], int]) -> int:
    """``main()``; a pool's meta.json refused (:data:`REFUSED`) is one line on stderr and exit code 2."""
    try:
        return main()
    except REFUSED as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def pool_policy(directory: Path | None, meta: dict[str, Any]) -> Path:
    """The policy zip a pool's meta.json names (a data file): a path that resolves inside the repository, else refused.

    The zip is unpickled, so a ``policy`` that is absolute, climbs out with ``..`` or is a symlink whose target lies
    outside the repository is refused (:class:`PoolFileError`) in one line naming the file and the field, before
    anything is read.
    """
    where = META_FILE if directory is None else Path(directory) / META_FILE
    name = meta.get("policy")
    if not isinstance(name, str) or not name:
        raise PoolFileError(f"{where}: policy = {name!r} is not a path; a pool names its policy file in the repository")
    if resolved_inside(REPO, name) is None:
        try:
            target = f"resolves to {(REPO / name).resolve()}"
        except (OSError, RuntimeError) as e:
            target = f"does not resolve ({e})"
        raise PoolFileError(f"{where}: policy = {name!r} {target}, outside the repository {REPO}; "
                         "a pool may name only a policy file in the repository")  # fmt: skip
    return REPO / name


def write_meta(directory: Path, meta: dict[str, Any]) -> None:
    atomic_write_json(Path(directory) / META_FILE, {**meta, "format": FORMAT, "format_version": FORMAT_VERSION})


ComponentSampler = Callable[[int, np.random.Generator], tuple[np.ndarray, np.ndarray]]
"""``sample_components(n, rng) -> (items, component names)``, as the library's component samplers."""


def _scorer(f: np.ndarray, size: int) -> Callable[[np.ndarray], np.ndarray]:
    """``score(items) = f[items]`` for an AVF's f precomputed at each of ``size`` items."""
    f = np.asarray(f, dtype=np.float64)
    if f.shape != (size,):
        raise ValueError(f"f has shape {f.shape}, expected ({size},): one score per pool entry")
    return lambda items: f[np.asarray(items, dtype=np.int64)]


def _component_sampler(
    sample: Callable[[int, np.random.Generator], np.ndarray], labels: np.ndarray, size: int
) -> ComponentSampler:
    """``sample`` with the component ``labels[item]`` of each item drawn."""
    labels = np.asarray(labels).astype(str)
    if labels.shape != (size,):
        raise ValueError(f"labels has shape {labels.shape}, expected ({size},): one component per pool entry")
    names, codes = np.unique(labels, return_inverse=True)  # gathering small codes is ~10x faster than strings

    def sample_components(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        items = sample(n, rng)
        return items, names[codes[items]]

    return sample_components


@dataclass
class OutcomePool:
    """A loaded pool: one row per episode, in episode order (blocks concatenated, gaps left out)."""

    x: np.ndarray
    """(N, d) initial conditions (float32 on disk, float64 here; exactly the values that ran)."""
    seed: np.ndarray
    failure: np.ndarray
    episode_return: np.ndarray
    length: np.ndarray
    index: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    wall_time_s: float = 0.0
    """Sum over blocks of the wall time the builder spent on them."""
    directory: Path | None = None
    robustness: np.ndarray | None = None
    """(N,) each episode's robustness (≤ 0 at a failure), if every block records it; else None."""

    def __len__(self) -> int:
        return len(self.x)

    @property
    def failures(self) -> int:
        return int(self.failure.sum())

    @property
    def p(self) -> float:
        """The pool's failure fraction: the exact p when P_X is uniform over the pool."""
        return float(self.failure.mean()) if len(self) else float("nan")

    @classmethod
    def load(
        cls, directory: str | os.PathLike[str], contiguous: bool = True, robust_prefix: bool = False
    ) -> OutcomePool:
        """Read a pool directory; with ``contiguous`` only the blocks 0..k-1 before the first gap.

        A pool built by several processes can have gaps while they run; the contiguous prefix is
        still a pool (a prefix of the fixed sequence). With ``robust_prefix``, only the blocks
        0..k-1 that record robustness (a pool whose column is still being added): a prefix too.
        """
        directory = Path(directory)
        meta = read_meta(directory)
        blocks = sorted(done_blocks(directory))
        if contiguous:
            blocks = [b for i, b in enumerate(blocks) if b == i]
        if robust_prefix:
            ok = [b for b in blocks if "robustness" in np.load(block_path(directory, b), allow_pickle=False).files]
            blocks = [b for i, b in enumerate(ok) if b == i and b in blocks]
        parts: list[dict[str, np.ndarray]] = []
        wall = 0.0
        for b in blocks:
            with np.load(block_path(directory, b), allow_pickle=False) as data:
                parts.append({k: data[k] for k in [*_ARRAYS, *(k for k in _OPTIONAL if k in data.files)]})
                wall += float(data["wall_time_s"])
        if not parts:
            raise ValueError(f"pool {directory} has no finished blocks yet")
        arrays = {k: np.concatenate([p[k] for p in parts]) for k in _ARRAYS}
        robustness = (
            np.concatenate([p["robustness"] for p in parts]).astype(np.float64)
            if all("robustness" in p for p in parts)
            else None
        )
        return cls(
            x=arrays["x"].astype(np.float64),
            seed=arrays["seed"],
            failure=arrays["failure"].astype(bool),
            episode_return=arrays["episode_return"].astype(np.float64),
            length=arrays["length"].astype(np.int64),
            index=arrays["index"],
            meta=meta,
            wall_time_s=wall,
            directory=directory,
            robustness=robustness,
        )

    # -- the seam: P_X = uniform over the entries, episodes answered by lookup ----------------------
    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` entry indices drawn uniformly with replacement: i.i.d. draws from P_X."""
        return rng.integers(len(self), size=n)

    def evaluate(self, items: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        """The stored C of entries ``items`` (each ran once with its own stored seed; ``seeds`` is not used)."""
        return self.failure[np.asarray(items, dtype=np.int64)]

    def scorer(self, f: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """``score(items) = f[items]``: an AVF's f at every entry, computed once."""
        return _scorer(f, len(self))

    def evaluate_robustness(self, items: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        """The stored (C, robustness) of entries ``items``, as a record array with those two fields.

        The evaluator of the methods that steer by robustness (:mod:`advgym.peers`); a pool built
        before its domain reported robustness has none (rebuild it with ``pool_robustness.py``).
        """
        if self.robustness is None:
            raise ValueError(f"pool {self.directory} records no robustness; add it with benchmarks/pool_robustness.py")
        rows = np.asarray(items, dtype=np.int64)
        out = np.empty(len(rows), dtype=[("failure", bool), ("robustness", np.float64)])
        out["failure"], out["robustness"] = self.failure[rows], self.robustness[rows]
        return out

    def component_sampler(self, labels: np.ndarray) -> ComponentSampler:
        """``sample_components(n, rng)``: :meth:`sample` with each entry's P_X component (``pool_components``)."""
        return _component_sampler(self.sample, labels, len(self))

    def search_seam(self) -> SearchSeam:
        """A sampler and evaluator for one search: entries not yet evaluated, each evaluated at most once."""
        return SearchSeam(self.failure)

    def summary(self) -> dict[str, Any]:
        """Size, failures and p with a 95% Clopper-Pearson interval."""
        from advgym.estimation import clopper_pearson

        low, high = clopper_pearson(self.failures, len(self))
        return {"episodes": len(self), "failures": self.failures, "p": self.p, "p_ci95": [low, high]}


class SearchSeam:
    """One search's view of a pool: ``sample`` draws distinct entries among those not yet evaluated.

    ``evaluate`` answers from the stored outcomes and retires the entries it answered, so a search
    never runs an entry twice; use it with ``lookahead=1`` (each proposal evaluated before the next
    draw). The state is an array of the entries left, ``available[:left]``, with swap-removal.
    Indices ``>= len(pool)`` may be answered by ``extra`` (e.g. real replays of a training list):
    ``extra(index, seed) -> C``.
    """

    def __init__(self, failure: np.ndarray, extra: Callable[[int, int], bool] | None = None) -> None:
        self.failure, self.extra = np.asarray(failure, dtype=bool), extra
        self.available = np.arange(len(self.failure))
        self.position = np.arange(len(self.failure))
        self.left = len(self.failure)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        pick = rng.choice(self.left, size=min(n, self.left), replace=False)
        return self.available[pick]

    def evaluate(self, items: np.ndarray, seeds: np.ndarray) -> list[bool]:
        out = []
        for item, seed in zip(np.asarray(items, dtype=np.int64), seeds, strict=True):
            if item >= len(self.failure):
                if self.extra is None:
                    raise ValueError(f"entry {item} is not in the pool of {len(self.failure)}")
                out.append(bool(self.extra(int(item), int(seed))))
                continue
            j = self.position[item]
            if j >= self.left:
                raise RuntimeError(f"pool entry {item} was evaluated twice in one search")
            last = self.available[self.left - 1]
            self.available[j], self.available[self.left - 1] = last, item
            self.position[last], self.position[item] = j, self.left - 1
            self.left -= 1
            out.append(bool(self.failure[item]))
        return out


def mixture_interval(counts: list[tuple[int, int]], weights: np.ndarray | list[float]) -> tuple[float, float]:
    """95 % interval for Σ_c w_c p_c from each component's (failures, episodes): every component's
    Clopper–Pearson interval at 1 - 0.05/C, mixed with the weights (Bonferroni over the C components)."""
    from advgym.estimation import clopper_pearson

    level = 1 - 0.05 / len(counts)
    bounds = np.array([clopper_pearson(f, n, level) for f, n in counts])
    w = np.asarray(weights, dtype=np.float64)
    return float(w @ bounds[:, 0]), float(w @ bounds[:, 1])


class MixturePool:
    """P_X as a mixture of component pools: component c with probability ``weights[c]``, then an entry of it.

    The pools are concatenated (entry ``i`` of component ``c`` is item ``offsets[c] + i``), so the
    library's methods run on it exactly as on one :class:`OutcomePool`; ``sample`` draws i.i.d. from
    the mixture and p is exactly ``Σ_c weights[c] · p_c``. Built from pools of one agent run under
    single components (``hard_fraction`` 1 and 0), it gives P_X at any mixing weight from the same
    episodes: the rare-regime benchmark's scaling in the hard fraction.
    """

    def __init__(self, pools: list[OutcomePool], weights: list[float] | np.ndarray) -> None:
        weights = np.asarray(weights, dtype=np.float64)
        if len(pools) != len(weights) or len(pools) == 0:
            raise ValueError(f"need one weight per pool, got {len(weights)} weights for {len(pools)} pools")
        if np.any(weights < 0) or not np.isclose(weights.sum(), 1.0):
            raise ValueError(f"weights must be non-negative and sum to 1, got {weights.tolist()}")
        if any(len(p) == 0 for p in pools):
            raise ValueError("every component pool needs at least one episode")
        self.pools, self.weights = pools, weights
        self.sizes = np.array([len(p) for p in pools], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)[:-1]])
        self.failure = np.concatenate([p.failure for p in pools])
        self.x = np.concatenate([p.x for p in pools])
        self.component = np.repeat(np.arange(len(pools)), self.sizes)

    def __len__(self) -> int:
        return int(self.sizes.sum())

    @property
    def component_p(self) -> np.ndarray:
        return np.array([p.p for p in self.pools])

    @property
    def p(self) -> float:
        """The mixture's failure probability, exactly (P_X := this mixture of the pools)."""
        return float(self.weights @ self.component_p)

    @property
    def failures(self) -> int:
        return int(self.failure.sum())

    def interval(self) -> tuple[float, float]:
        """95 % interval for :attr:`p` from the component pools' sizes and failures (:func:`mixture_interval`)."""
        return mixture_interval([(p.failures, len(p)) for p in self.pools], self.weights)

    @property
    def entry_probability(self) -> np.ndarray:
        """P_X of each item: ``weights[c] / len(pool c)``."""
        return (self.weights / self.sizes)[self.component]

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` items drawn i.i.d. from the mixture."""
        component = rng.choice(len(self.pools), size=n, p=self.weights)
        return self.offsets[component] + np.floor(rng.random(n) * self.sizes[component]).astype(np.int64)

    def evaluate(self, items: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        """The stored C of ``items`` (``seeds`` is not used: each entry ran once with its own seed)."""
        return self.failure[np.asarray(items, dtype=np.int64)]

    def scorer(self, f: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """``score(items) = f[items]``, with f given for every item of the concatenation."""
        return _scorer(f, len(self))

    def component_sampler(self, labels: np.ndarray) -> ComponentSampler:
        """``sample_components(n, rng)``: :meth:`sample` with each item's P_X component (``labels`` per item)."""
        return _component_sampler(self.sample, labels, len(self))

    def search_seam(self) -> MixtureSearchSeam:
        """One search's sampler and evaluator: each entry handed out at most once (per component)."""
        return MixtureSearchSeam(self)


class MixtureSearchSeam:
    """A :class:`SearchSeam` per component; each draw picks its component from the mixture weights first."""

    def __init__(self, mixture: MixturePool) -> None:
        self.mixture = mixture
        self.seams = [SearchSeam(p.failure) for p in mixture.pools]

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        component = rng.choice(len(self.seams), size=n, p=self.mixture.weights)
        counts = np.bincount(component, minlength=len(self.seams))
        parts = [
            self.mixture.offsets[c] + seam.sample(int(k), rng)
            for c, (seam, k) in enumerate(zip(self.seams, counts, strict=True))
            if k
        ]
        return rng.permutation(np.concatenate(parts)) if parts else np.zeros(0, dtype=np.int64)

    def evaluate(self, items: np.ndarray, seeds: np.ndarray) -> list[bool]:
        out = []
        for item, seed in zip(np.asarray(items, dtype=np.int64), seeds, strict=True):
            c = int(np.searchsorted(self.mixture.offsets, item, side="right") - 1)
            out.extend(self.seams[c].evaluate(np.array([item - self.mixture.offsets[c]]), np.array([seed])))
        return out
