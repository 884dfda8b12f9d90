"""The cache of fitted AVFs: an AVF is fitted once per dataset and trainer setting, then reused.

:func:`load_or_fit_avf` keys an AVF by :func:`avf_cache_key`: the SHA-256 of the dataset's files
(:func:`dataset_fingerprint`), the trainer's settings and the advgym version. It stores it under
:func:`default_cache_root` (``<run>/avf-cache/<key>/``, beside the data), so a rerun of
``advgym-evaluate`` on the same data skips the fit and behaves bit for bit the same.

Example:
    >>> from advgym.avf.cache import avf_cache_key
    >>> len(avf_cache_key("0" * 64, {"arch": "mlp"}))
    16

"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import advgym
from advgym.avf.model import NeuralAVF
from advgym.common.hashing import files_sha256, json_sha256
from advgym.data.dataset import default_mode


def dataset_fingerprint(directory: str | os.PathLike[str]) -> str:
    """SHA-256 over a dataset directory's ``meta.json`` and shards (names and contents), in name order."""
    files = [p for p in Path(directory).iterdir() if p.is_file() and (p.name == "meta.json" or p.suffix == ".npz")]
    return files_sha256(sorted(files))


def avf_cache_key(data_fingerprint: str, settings: dict[str, Any]) -> str:
    """Return the cache key of an AVF fitted on data with ``data_fingerprint`` with trainer ``settings``."""
    return json_sha256({"data": data_fingerprint, "settings": settings})[:16]


def avf_key(data_dir: str | os.PathLike[str], trainer: Any) -> str:
    """The key of the AVF ``trainer`` fits on the dataset in ``data_dir``: data, trainer settings, advgym version.

    The one rule by which a fitted AVF is reused, by this cache and by ``advgym-evaluate``'s own
    copy of the AVF in its output directory.
    """
    settings = {"trainer": trainer.config(), "network": trainer.network_config(), "advgym": advgym.__version__}
    return avf_cache_key(dataset_fingerprint(data_dir), settings)


def default_cache_root(data_dir: Path) -> Path:
    """``<run>/avf-cache`` beside the dataset, or ``~/.cache/advgym/avf-cache`` if that is not writable."""
    beside = data_dir.resolve().parent / "avf-cache"
    try:
        beside.mkdir(parents=True, exist_ok=True)
        if os.access(beside, os.W_OK):
            ignore = beside / ".gitignore"
            if not ignore.exists():  # a cache inside a repository (e.g. a committed agent) stays out of git
                ignore.write_text("# written by advgym: fitted AVFs cached by advgym-evaluate\n*\n")
            return beside
    except OSError:
        pass
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "advgym" / "avf-cache"


def load_or_fit_avf(
    data_dir: str | os.PathLike[str],
    dataset: Any,
    trainer: Any,
    cache_root: str | os.PathLike[str] | None = None,
    device: str = "cpu",
) -> tuple[NeuralAVF, dict[str, Any]]:
    """Return the AVF ``trainer`` fits on ``dataset``, from the cache if it was fitted before.

    The key hashes the dataset files (:func:`dataset_fingerprint`), the trainer's settings and the
    advgym version; the AVF is written to a temporary directory and renamed into place, so a
    half-written AVF is never read and two evaluations can fit at once.

    If the cache cannot be written (a read-only run directory, and no writable home cache), it
    warns (``RuntimeWarning``) and returns the fitted AVF uncached, with ``path`` None.

    Returns:
        (the AVF, ``{"source": "cache" | "fitted", "path", "key", "fit_time_s"}``).

    """
    data_dir = Path(data_dir)
    key = avf_key(data_dir, trainer)
    root = Path(cache_root) if cache_root is not None else default_cache_root(data_dir)
    path = root / key
    if (path / "avf.json").is_file():
        try:
            return NeuralAVF.load(path, device=device), _info("cache", path, key, 0.0)
        except (ValueError, OSError) as e:
            raise ValueError(f"the cached AVF {path} cannot be read ({e}); delete that directory and run again "
                             "(the AVF is fitted anew)") from None  # fmt: skip
    start = time.perf_counter()
    avf = trainer.fit(dataset)
    fit_time = time.perf_counter() - start
    try:
        _store(avf, root, key)
    except OSError as e:  # a read-only run directory and home: the fit is not lost, only not cached
        warnings.warn(
            f"cannot cache the fitted AVF in {root} ({e}); going on without the cache "
            "(the next evaluation of this data fits it again)",
            RuntimeWarning,
            stacklevel=2,
        )
        return _read_back(avf, device), _info("fitted", None, key, fit_time)
    # Use the AVF as read back from disk, so a rerun (which loads it) behaves bit for bit the same.
    return NeuralAVF.load(path, device=device), _info("fitted", path, key, fit_time)


def _store(avf: NeuralAVF, root: Path, key: str) -> None:
    """Save ``avf`` as ``root/key`` through a temporary directory renamed into place."""
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=root))
    try:
        os.chmod(tmp, default_mode(directory=True))  # mkdtemp makes it 0o700 whatever the umask
        avf.save(tmp)
        try:
            os.replace(tmp, root / key)
        except OSError:  # another evaluation put the same AVF there first
            if not (root / key / "avf.json").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _read_back(avf: NeuralAVF, device: str) -> NeuralAVF:
    """``avf`` saved and loaded again (as a cached one would be), or as it is if there is no temporary directory."""
    try:
        with tempfile.TemporaryDirectory(prefix="advgym-avf-") as tmp:
            return NeuralAVF.load(avf.save(tmp), device=device)
    except OSError:
        return avf


def _info(source: str, path: Path | None, key: str, fit_time_s: float) -> dict[str, Any]:
    return {"source": source, "path": None if path is None else str(path), "key": key, "fit_time_s": fit_time_s}
