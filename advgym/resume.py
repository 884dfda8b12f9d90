"""Where this module's names went (it held the episode log and the AVF cache together).

* :mod:`advgym.episode_log` — :class:`EpisodeLog`, :class:`CachedEngine`, :func:`context_key`;
* :mod:`advgym.avf_cache` — :func:`load_or_fit_avf`, :func:`dataset_fingerprint`,
  :func:`avf_cache_key`, :func:`default_cache_root`;
* :mod:`advgym.hashing` — :func:`file_sha256`.

Import them from there; these re-exports remain only for scripts written against the old module.
"""

from __future__ import annotations

from advgym.avf_cache import avf_cache_key, dataset_fingerprint, default_cache_root, load_or_fit_avf
from advgym.episode_log import CachedEngine, EpisodeLog, RunningEstimate, context_key
from advgym.hashing import file_sha256

__all__ = [
    "CachedEngine",
    "EpisodeLog",
    "RunningEstimate",
    "avf_cache_key",
    "context_key",
    "dataset_fingerprint",
    "default_cache_root",
    "file_sha256",
    "load_or_fit_avf",
]
