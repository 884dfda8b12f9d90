"""`FailureDataset`: the (x, θ, C) records the AVF is fitted on, stored pickle-free.

On disk a dataset is a directory::

    meta.json                 env id, wrapper config, x and θ names, versions, total timesteps
    shard-000000.npz ...      one or more shards; arrays x, theta, failure, episode_return,
                              length, timestep, env_index, source (np.load(..., allow_pickle=False))

so a newcomer can read it with numpy and json alone::

    shards = sorted(Path(d).glob("shard-*.npz"))
    x = np.concatenate([np.load(s)["x"] for s in shards])
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from advgym.data.theta import THETA_NAMES
from advgym.wrappers.config import loads_json, shown

FORMAT_VERSION = 1
META_FILE = "meta.json"
SHARD_GLOB = "shard-*.npz"
SOURCE_NAMES = ("P_X", "avf_proposal")
"""Values of the ``source`` array: which distribution an episode's x was drawn from (see :mod:`advgym.hardening`)."""
_EXTRAS = ("episode_return", "length", "timestep", "env_index", "source")
_COUNTS = ("length", "timestep", "env_index", "source")
_OPTIONAL = ("source",)
"""Arrays a shard may lack (written before they existed); they load as zeros, which is what they were."""
_DTYPES = {
    "x": np.float64,
    "theta": np.float64,
    "failure": np.bool_,
    "episode_return": np.float64,
    "length": np.int64,
    "timestep": np.int64,
    "env_index": np.int64,
    "source": np.int8,
}


def _umask() -> int:
    """The process's umask: read from ``/proc/self/status`` where there is one, else set and restored."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # the portable way, not thread-safe: another thread's file may get 0o022 meanwhile
    os.umask(mask)
    return mask


def default_mode(directory: bool = False) -> int:
    """The permissions ``open`` (0o666) or ``mkdir`` (0o777) give a new file or directory under the umask.

    ``tempfile`` creates its files 0o600 and directories 0o700 whatever the umask; what advgym
    writes through them is chmod-ed to this, so another user of a shared run directory can read it.
    """
    return (0o777 if directory else 0o666) & ~_umask()


def atomic_write_bytes(path: Path, write: Any) -> None:
    """Write a file atomically: ``write(fileobj)`` into a temp file beside ``path``, fsync, rename.

    The file gets the permissions a plain ``open(path, "w")`` would (:func:`default_mode`).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with contextlib.suppress(OSError):  # a file system without permissions keeps its own
            os.chmod(tmp, default_mode())
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError) and e.filename is None:  # a write refused (a full disk): name the file
            raise OSError(e.errno, e.strerror, str(path)) from e
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON atomically."""
    atomic_write_bytes(path, lambda f: f.write(json.dumps(obj, indent=2, sort_keys=True).encode()))


@dataclass
class FailureDataset:
    """Episodes recorded during training: initial condition x, agent features θ and failure flag C.

    Attributes:
        x: (N, d) initial conditions, columns named ``meta["initial_condition_names"]``.
        theta: (N, k) agent features, columns named ``meta["theta_names"]`` (progress, noise in [0, 1]).
        failure: (N,) bool, whether the episode ended in a catastrophic failure.
        meta: env id, wrapper config, names, versions, total timesteps (JSON-able).
        episode_return, length, timestep, env_index: per-episode extras (zeros when unknown).
        source: (N,) index into ``SOURCE_NAMES`` of the distribution x was drawn from: 0 = P_X,
            1 = an AVF proposal (:class:`~advgym.hardening.curriculum.AVFCurriculumCallback`). Zeros when
            unknown, as in datasets recorded before the field existed (all drawn from P_X).
    """

    x: np.ndarray
    theta: np.ndarray
    failure: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    episode_return: np.ndarray | None = None
    length: np.ndarray | None = None
    timestep: np.ndarray | None = None
    env_index: np.ndarray | None = None
    source: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.x = np.asarray(self.x, dtype=np.float64)
        if self.x.ndim != 2:
            raise ValueError(f"x must have shape (N, d), got {self.x.shape}")
        n = len(self.x)
        theta = np.asarray(self.theta, dtype=np.float64)
        self.theta = theta if theta.ndim == 2 and len(theta) == n else theta.reshape(n, -1)  # (0, k) stays (0, k)
        self.failure = np.asarray(self.failure).astype(np.bool_).reshape(n)
        for name in _EXTRAS:
            value = getattr(self, name)
            arr: np.ndarray = (
                np.zeros(n, dtype=_DTYPES[name]) if value is None else np.asarray(value, dtype=_DTYPES[name])
            )
            if arr.shape != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
            setattr(self, name, arr)
        self.meta = dict(self.meta)
        self.meta.setdefault("theta_names", list(THETA_NAMES[: self.theta.shape[1]]))
        self.meta.setdefault("initial_condition_names", [f"x{i}" for i in range(self.x.shape[1])])
        if len(self.meta["initial_condition_names"]) != self.x.shape[1]:
            raise ValueError(
                f"meta lists {len(self.meta['initial_condition_names'])} initial_condition_names "
                f"but x has {self.x.shape[1]} columns"
            )

    def __len__(self) -> int:
        return len(self.x)

    @property
    def env_id(self) -> str | None:
        return self.meta.get("env_id")

    @property
    def initial_condition_names(self) -> tuple[str, ...]:
        return tuple(self.meta["initial_condition_names"])

    @property
    def theta_names(self) -> tuple[str, ...]:
        return tuple(self.meta["theta_names"])

    def arrays(self) -> dict[str, np.ndarray]:
        """The per-episode arrays by name (what a shard holds)."""
        return {name: getattr(self, name) for name in _DTYPES}

    def subset(self, index: np.ndarray | slice) -> FailureDataset:
        """The episodes selected by ``index`` (a boolean mask, integer indices or a slice)."""
        return FailureDataset(meta=self.meta, **{k: v[index] for k, v in self.arrays().items()})

    def split(
        self, held_out_fraction: float = 0.2, seed: int = 0, *, latest: bool = False
    ) -> tuple[FailureDataset, FailureDataset]:
        """(train, held-out) split: random and stratified by failure, or with ``latest`` the latest episodes held out.

        The latest episodes (:meth:`recency_order`) are those of the agents nearest the one under
        test, so a held-out part of them measures how well a fit extrapolates toward θ_final, which
        a random split (interpolation between episodes of the same agents) does not.
        """
        if not 0.0 < held_out_fraction < 1.0:
            raise ValueError(f"held_out_fraction must be in (0, 1), got {held_out_fraction!r}")
        if latest:
            order = self.recency_order()
            n_held = round(held_out_fraction * len(self))
            held_rows = order[len(self) - n_held :]
            mask = np.zeros(len(self), dtype=bool)
            mask[held_rows] = True
            return self.subset(~mask), self.subset(mask)
        rng = np.random.default_rng(seed)
        held = np.zeros(len(self), dtype=bool)
        for label in (False, True):
            idx = np.flatnonzero(self.failure == label)
            rng.shuffle(idx)
            held[idx[: round(held_out_fraction * len(idx))]] = True
        return self.subset(~held), self.subset(held)

    def recency_order(self) -> np.ndarray:
        """Row indices from the oldest episode to the latest: by timestep, then training progress, then row."""
        names = self.theta_names
        progress = self.theta[:, names.index("progress")] if "progress" in names else np.zeros(len(self))
        assert self.timestep is not None
        return np.lexsort((np.arange(len(self)), progress, self.timestep))

    def since_progress(self, min_progress: float) -> FailureDataset:
        """The episodes recorded at training progress ≥ ``min_progress`` (the paper drops the start of training)."""
        if "progress" not in self.theta_names:
            raise ValueError(f"min_progress needs a 'progress' column in theta, got theta names {self.theta_names}")
        if not 0.0 <= min_progress < 1.0:
            raise ValueError(f"min_progress must be in [0, 1), got {min_progress!r}")
        return self.subset(self.theta[:, self.theta_names.index("progress")] >= min_progress)

    @staticmethod
    def concatenate(datasets: Sequence[FailureDataset]) -> FailureDataset:
        """Join datasets of the same env (same x and θ names); meta is taken from the first."""
        if not datasets:
            raise ValueError("concatenate needs at least one dataset")
        first = datasets[0]
        for other in datasets[1:]:
            if other.initial_condition_names != first.initial_condition_names:
                raise ValueError(
                    f"cannot concatenate datasets with different initial_condition_names: "
                    f"{first.initial_condition_names} vs {other.initial_condition_names}"
                )
            if other.theta_names != first.theta_names:
                raise ValueError(
                    f"cannot concatenate datasets with theta_names {first.theta_names} vs {other.theta_names}"
                )
        arrays = {k: np.concatenate([getattr(d, k) for d in datasets]) for k in _DTYPES}
        return FailureDataset(meta=first.meta, **arrays)

    # -- files ------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the dataset as ``meta.json`` plus one shard into directory ``path`` (replacing shards)."""
        directory = Path(path)
        directory.mkdir(parents=True, exist_ok=True)
        for old in directory.glob(SHARD_GLOB):
            old.unlink()
        write_shard(directory / "shard-000000.npz", self.arrays())
        write_meta(directory, self.meta)
        return directory

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> FailureDataset:
        """Read a dataset directory written by :meth:`save` or :class:`~advgym.AVFDataCallback`."""
        directory = Path(path)
        if directory.is_file():
            raise FileNotFoundError(f"{str(directory)!r} is a file, not a dataset directory (give its parent)")
        if not directory.is_dir():
            raise FileNotFoundError(f"dataset directory {str(directory)!r} does not exist")
        meta = read_meta(directory)
        shards = sorted(directory.glob(SHARD_GLOB))
        if not shards:
            raise ValueError(f"dataset {str(directory)!r} holds no {SHARD_GLOB} shards")
        parts = [read_shard(s, meta) for s in shards]
        widths = {p["x"].shape[1] for p in parts} | {len(meta["initial_condition_names"])}
        if len(widths) != 1:
            raise ValueError(f"dataset {str(directory)!r}: shards have x widths {sorted(widths)}")
        _check_no_row_repeated_across(shards, parts)
        arrays = {k: np.concatenate([p[k] for p in parts]) for k in _DTYPES}
        return cls(meta=meta, **arrays)


def _check_no_row_repeated_across(shards: list[Path], parts: list[dict[str, np.ndarray]]) -> None:
    """Refuse a row of one shard that repeats a row of another, every array alike: a shard copied under a new name.

    Rows the callback writes differ at least in (timestep, env_index), so a repeat across shards is a copy,
    and a copy would put the same episode on both sides of the AVF's held-out split (its reported AUC
    inflated by the leak). Rows repeated inside one shard are left alone: a dataset made by hand without
    timesteps (all zeros) may legitimately hold the same x and outcome twice.
    """
    if len(parts) < 2:
        return
    columns = [np.ascontiguousarray(p[k], dtype=_DTYPES[k]).reshape(len(p["x"]), -1).view(np.uint8)
               for p in parts for k in _DTYPES]  # fmt: skip
    per_shard = len(_DTYPES)
    rows = np.concatenate([np.hstack(columns[i * per_shard : (i + 1) * per_shard]) for i in range(len(parts))])
    rows = np.ascontiguousarray(rows).view(np.dtype((np.void, rows.shape[1]))).ravel()
    owner = np.concatenate([np.full(len(p["x"]), i) for i, p in enumerate(parts)])
    _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
    original = first[inverse.ravel()]  # each row's first occurrence, in shard order
    repeats = np.flatnonzero(owner != owner[original])
    if len(repeats) == 0:
        return
    offsets = np.concatenate([[0], np.cumsum([len(p["x"]) for p in parts])])
    k = int(repeats[0])
    copy, source = int(owner[k]), int(owner[original[k]])
    count, size = int(np.sum(owner[repeats] == copy)), len(parts[copy]["x"])
    what = "all" if count == size else f"{count} of"
    raise ValueError(
        f"{shards[copy]}: {what} its {size} rows repeat rows of {shards[source].name} (row {k - offsets[copy]} is "
        f"its row {int(original[k]) - offsets[source]}), a shard copied under a new name; the AVF would be fitted "
        "and held out on the same episodes: remove the copy"
    )


def write_shard(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write one shard atomically (temp file, fsync, rename)."""
    atomic_write_bytes(path, lambda f: np.savez(f, **arrays))  # type: ignore[arg-type]


def write_meta(directory: Path, meta: dict[str, Any]) -> None:
    """Write ``meta.json`` atomically, stamped with the format version."""
    atomic_write_json(directory / META_FILE, {**meta, "format_version": FORMAT_VERSION})


_META_FIELDS: dict[str, tuple[type, str, int | None]] = {
    "env_id": (str, "an env id (a string)", None),
    "env_config": (dict, "an object of gym.make keyword arguments", None),
    "versions": (dict, "an object of library versions", None),
    "build": (dict, "an object of library versions and CPU (advgym.versions.build)", None),
    "total_timesteps": (int, "a non-negative integer", 0),
    "n_envs": (int, "a positive integer", 1),
    "algorithm": (str, "an algorithm name (a string)", None),
}
"""The optional fields of ``meta.json`` that advgym reads: (type, what it is, minimum); each may be absent or null."""


def read_meta(directory: Path) -> dict[str, Any]:
    """Read and check ``meta.json`` of a dataset directory."""
    path = directory / META_FILE
    if not path.is_file():
        if (directory / "dataset" / META_FILE).is_file():  # a run directory of AVFDataCallback
            hint = f"load {str(directory / 'dataset')!r} instead"
        else:
            hint = "is it a FailureDataset directory?"
        raise FileNotFoundError(f"dataset {str(directory)!r} has no {META_FILE}; {hint}")
    try:
        meta = loads_json(path.read_text(), str(path))
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    version = meta.get("format_version") if isinstance(meta, dict) else None
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{path}: unknown dataset format_version {shown(version)}; this advgym reads version {FORMAT_VERSION}"
        )
    for key in ("initial_condition_names", "theta_names"):
        names = meta.get(key)
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise ValueError(f"{path}: missing or malformed {key!r} (a list of names: strings), got {shown(names)}")
    for key, (kind, what, minimum) in _META_FIELDS.items():
        value = meta.get(key)
        if value is None:
            continue
        wrong_type = not isinstance(value, kind) or isinstance(value, bool)
        if wrong_type or (minimum is not None and value < minimum):
            raise ValueError(f"{path}: {key!r} must be {what}, got {shown(value)}; fix it or record the dataset again")
    return meta


def read_shard(path: Path, meta: dict[str, Any]) -> dict[str, np.ndarray]:
    """Load one shard with ``allow_pickle=False`` and check its arrays against ``meta``."""
    try:
        with np.load(path, allow_pickle=False) as data:
            if not hasattr(data, "files"):  # a bare .npy array, not a shard's archive of named arrays
                raise ValueError("a single array, not an archive of named arrays")
            arrays = {k: data[k] for k in _DTYPES if k in data.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        # numpy's own message about pickled data advises unpickling it: a shard is never unpickled
        reason = "not an .npz archive of plain arrays" if "pickle" in str(e) else " ".join(str(e).split())
        raise ValueError(f"{path}: corrupt or truncated shard ({reason}); restore it from a copy, or remove it "
                         "(advgym never unpickles a shard)") from None  # fmt: skip
    missing = [k for k in _DTYPES if k not in arrays and k not in _OPTIONAL]
    if missing:
        raise ValueError(f"{path}: shard lacks arrays {missing}")
    n, d, k = len(arrays["x"]), len(meta["initial_condition_names"]), len(meta["theta_names"])
    for name in _OPTIONAL:
        arrays.setdefault(name, np.zeros(n, dtype=_DTYPES[name]))
    if arrays["x"].shape != (n, d):
        raise ValueError(f"{path}: x has shape {arrays['x'].shape}, meta.json names {d} components")
    if arrays["theta"].shape != (n, k):
        raise ValueError(f"{path}: theta has shape {arrays['theta'].shape}, expected ({n}, {k})")
    for name in ("failure", *_EXTRAS):
        if arrays[name].shape != (n,):
            raise ValueError(f"{path}: {name} has shape {arrays[name].shape}, expected ({n},)")
    _check_shard_values(path, arrays)
    return {k: v.astype(_DTYPES[k], copy=False) for k, v in arrays.items()}


def _check_shard_values(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Refuse values a shard's arrays cannot hold, naming the array and the row: checked, never coerced.

    ``failure`` is a flag (booleans, or the numbers 0 and 1), ``x`` and ``theta`` finite numbers,
    the counts (``length``, ``timestep``, ``env_index``, ``source``) integers.
    """

    def refuse(name: str, row: int, value: Any, expected: str) -> None:
        raise ValueError(f"{path}: {name} of row {row} is {value!r}, {expected}; the shard was changed since it was "
                         "written: restore it from a copy, or remove it")  # fmt: skip

    for name, values in arrays.items():
        kind = values.dtype.kind
        if kind not in "biuf":
            raise ValueError(f"{path}: {name} holds {values.dtype} values, not numbers; restore the shard or remove it")
        flat = values.reshape(len(values), -1)
        if name == "failure":
            bad = np.flatnonzero((values != 0) & (values != 1)) if kind != "b" else np.array([], dtype=int)
            if bad.size:
                refuse(name, int(bad[0]), values[bad[0]].item(), "not a failure flag (0/1, false/true)")
        elif name in ("x", "theta"):
            bad = np.flatnonzero(~np.isfinite(flat.astype(np.float64)).all(axis=1))
            if bad.size:
                refuse(name, int(bad[0]), flat[bad[0]].tolist(), "not finite numbers")
        elif name in _COUNTS and kind == "f":
            bad = np.flatnonzero(~np.isfinite(values) | (values != np.round(values)))
            if bad.size:
                refuse(name, int(bad[0]), values[bad[0]].item(), "not an integer")
