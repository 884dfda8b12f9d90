"""The component of P_X's mixture each outcome pool entry came from (the pool's x are reproducible from its seed)."""

from __future__ import annotations

import numpy as np

import advgym  # noqa: F401  (registers the env ids)
from advgym.engine.envs import get_initial_condition_wrapper
from harness.outcome_pool import OutcomePool, block_components, pool_env_spec


def components(pool: OutcomePool) -> np.ndarray:
    """The P_X component each pool entry was drawn from (e.g. ``"benign"``, ``"cut_in"``; ``"nominal"``, ``"hard"``).

    Re-draws every block from its seed (``block_components``, i.e. the wrapper's
    ``sample_components``) and checks that it gives the pool's x, so a label is never attached to an
    x it was not drawn with.
    """
    meta = pool.meta
    env = pool_env_spec(pool.directory, meta, "env_config").make()
    wrapper = get_initial_condition_wrapper(env)
    seed, size = int(meta["seed"]), int(meta["block_size"])
    labels = np.empty(len(pool), dtype=object)
    blocks = pool.index // size
    for block in np.unique(blocks):
        rows = np.flatnonzero(blocks == block)
        x, kinds = block_components(wrapper, seed, int(block), size)
        offsets = pool.index[rows] - block * size
        if not np.array_equal(x[offsets], pool.x[rows].astype(np.float32)):
            raise ValueError(f"pool {meta.get('agent')}: block {block} does not re-draw to its x")
        labels[rows] = kinds[offsets]
    env.close()
    return labels
