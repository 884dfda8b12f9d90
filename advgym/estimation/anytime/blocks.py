"""Sequences drawn in blocks as they are read: an anytime run's proposals, x's and seeds, up to any cap.

An anytime run (:func:`advgym.estimation.anytime.run_sequence`) may stop after a few hundred
episodes of a cap of a million, or of 10¹²: its episodes are a prefix of one sequence that does not
depend on the cap (block b of VMC's x's from ``default_rng([seed, 12, b])``, of the AVF's proposals
from ``default_rng([seed, 24, b])``; episode i's seed from ``(seed, i)``). These classes hold such a
sequence without drawing it: a slice draws (and keeps) only the blocks it covers, so the first
episode starts at once and the memory is that of the episodes read.

Example:
    >>> rows = BlockRows(10**12, 4, lambda b: (np.arange(4) + 4 * b,))
    >>> column = rows.column(0)
    >>> len(column), column[5:8].tolist(), rows.blocks_drawn
    (1000000000000, [5, 6, 7], 2)

"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from advgym.engine.episode import episode_seeds

MAX_ARRAY_ROWS = 10**8
"""The longest sequence :meth:`BlockColumn.__array__` turns into one array; a longer one is read by slices."""


class BlockRows:
    """Rows ``0 .. n - 1`` made of blocks of ``block`` rows, block ``b`` being ``draw(b)`` (a tuple of arrays).

    Each array of a block has ``block`` rows (the last block's rows past ``n`` are drawn and unused,
    as the sequence is the same for every ``n``). Blocks are drawn once, when a slice first covers them.
    """

    def __init__(self, n: int, block: int, draw: Callable[[int], tuple[np.ndarray, ...]]) -> None:
        if n < 0 or block < 1:
            raise ValueError(f"need n >= 0 and block >= 1, got n={n}, block={block}")
        self.n, self.block, self._draw = int(n), int(block), draw
        self._blocks: list[tuple[np.ndarray, ...]] = []

    @property
    def blocks_drawn(self) -> int:
        """How many blocks have been drawn so far (always a prefix: blocks 0 .. this - 1)."""
        return len(self._blocks)

    def drawn(self) -> list[tuple[np.ndarray, ...]]:
        """The blocks drawn so far, in order."""
        return list(self._blocks)

    def column(self, k: int) -> BlockColumn:
        """Array ``k`` of every block, as one sequence of ``n`` rows."""
        return BlockColumn(self, k)

    def rows(self, k: int, start: int, stop: int) -> np.ndarray:
        """Rows ``start .. stop - 1`` of array ``k`` (drawing the blocks they need)."""
        start, stop = max(0, start), min(stop, self.n)
        if stop <= start:
            empty: np.ndarray = self._block(0)[k][:0] if self.n else np.zeros(0)
            return empty
        first, last = start // self.block, (stop - 1) // self.block
        parts = [self._block(b)[k] for b in range(first, last + 1)]
        joined = parts[0] if len(parts) == 1 else np.concatenate(parts)
        offset = first * self.block
        return joined[start - offset : stop - offset]

    def _block(self, b: int) -> tuple[np.ndarray, ...]:
        while len(self._blocks) <= b:  # in order: the blocks drawn are always 0 .. b
            self._blocks.append(tuple(np.asarray(a) for a in self._draw(len(self._blocks))))
        return self._blocks[b]


class BlockColumn:
    """One array of a :class:`BlockRows`, read by slices (``column[a:b]``) or by index."""

    def __init__(self, rows: BlockRows, k: int) -> None:
        self._rows, self._k = rows, k

    def __len__(self) -> int:
        return self._rows.n

    def __getitem__(self, key: int | slice) -> np.ndarray:
        if isinstance(key, slice):
            start, stop, step = key.indices(self._rows.n)
            if step != 1:
                raise ValueError("a block sequence is read by contiguous slices")
            return self._rows.rows(self._k, start, stop)
        i = int(key) + (self._rows.n if int(key) < 0 else 0)
        if not 0 <= i < self._rows.n:
            raise IndexError(f"index {key} out of range for {self._rows.n} rows")
        return self._rows.rows(self._k, i, i + 1)[0]

    def __array__(self, dtype: Any = None, copy: object = None) -> np.ndarray:
        """All ``n`` rows at once (``np.asarray(column)``), for a sequence short enough to hold."""
        if self._rows.n > MAX_ARRAY_ROWS:
            raise TypeError(f"a sequence of {self._rows.n} rows drawn in blocks is read by slices, not as one array")
        rows = self._rows.rows(self._k, 0, self._rows.n)
        return rows if dtype is None else rows.astype(dtype)


class EpisodeSeeds:
    """:func:`~advgym.engine.episode.episode_seeds` of episodes ``0 .. n - 1``, computed for the slices read."""

    def __init__(self, seed: int, n: int) -> None:
        self.seed, self.n = seed, int(n)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, key: slice) -> np.ndarray:
        start, stop, step = key.indices(self.n)
        if step != 1:
            raise ValueError("episode seeds are read by contiguous slices")
        return episode_seeds(self.seed, max(stop - start, 0), start)


def proposal_draws(acceptance: object, default: int) -> int:
    """The P_X draws behind a lazily drawn plan's blocks so far (the blocks' third array), else ``default``."""
    if not isinstance(acceptance, BlockColumn):
        return default
    return int(sum(int(block[2][0]) for block in acceptance._rows.drawn()))
