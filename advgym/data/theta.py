"""θ: the features of the agent that played an episode, and the one place its columns are named.

θ = (progress, noise): training progress ``num_timesteps / total_timesteps`` in [0, 1] and the
exploration-noise level in [0, 1] (Uesato et al. 2019, Section 3.3). :class:`~advgym.AVFDataCallback`
records it for every training episode, ``checkpoints/index.json`` for every checkpoint, and the AVF
is queried at it. Files name θ's columns (``theta_names`` in a dataset's ``meta.json`` and in
``avf.json``); code builds θ with :func:`theta_vector` and reads a column with :func:`theta_column`,
never by position.

Example:
    >>> from advgym.data.theta import THETA_NAMES, theta_column, theta_vector
    >>> theta = theta_vector(progress=0.25, noise=0.1)
    >>> theta.tolist(), float(theta_column(theta, THETA_NAMES, "noise"))
    ([0.25, 0.1], 0.1)

"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

THETA_NAMES = ("progress", "noise")
"""θ's columns as :class:`~advgym.AVFDataCallback` records them."""
FINAL_THETA = {"progress": 1.0, "noise": 0.0}
"""θ of the agent under test when an AVF is queried with ``theta=None``: fully trained, no exploration noise."""


def theta_index(names: Sequence[str], name: str) -> int:
    """The column of component ``name`` in a θ whose columns are ``names``; ValueError if it has none."""
    names = tuple(names)
    if name not in names:
        raise ValueError(f"θ has no {name!r} component; its components are {names}")
    return names.index(name)


def theta_column(theta: np.ndarray | Sequence[float], names: Sequence[str], name: str) -> np.ndarray:
    """Component ``name`` of one θ (shape (k,): a 0-d array) or of many (shape (N, k): shape (N,))."""
    values = np.asarray(theta, dtype=np.float64)
    if values.shape[-1:] != (len(names),):
        raise ValueError(f"θ has shape {values.shape}, expected (..., {len(names)}) for components {tuple(names)}")
    return values[..., theta_index(names, name)]


def theta_vector(progress: float, noise: float = 0.0, names: Sequence[str] = THETA_NAMES) -> np.ndarray:
    """θ of an agent at training ``progress`` with exploration ``noise``, its columns in the order of ``names``."""
    values = {"progress": float(progress), "noise": float(noise)}
    unknown = [name for name in names if name not in values]
    if unknown:
        raise ValueError(f"θ components {unknown} are not progress or noise; build such a θ by hand")
    return np.array([values[name] for name in names], dtype=np.float64)


def final_theta(names: Sequence[str] = THETA_NAMES) -> np.ndarray:
    """θ of the final agent (:data:`FINAL_THETA`) for these θ names; ValueError for other names."""
    unknown = [name for name in names if name not in FINAL_THETA]
    if unknown:
        raise ValueError(
            f"θ components {unknown} have no final-agent value (advgym knows {', '.join(FINAL_THETA)}): record θ as "
            "AVFDataCallback does, or, in Python, give the AVF's theta_default (NeuralAVF(..., theta_default=...))"
        )
    return np.array([FINAL_THETA[name] for name in names], dtype=np.float64)
