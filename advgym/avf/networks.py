"""The torch networks behind an AVF: the paper's MLP and its simplified Differentiable Neural Dictionary.

Both take *standardised* inputs ``u = (x, θ)`` (the :class:`~advgym.avf.model.AVF` standardises) and
return failure probabilities. Uesato et al. (2019), Appendix E.1:

* :class:`MLPNetwork` — 4 hidden layers of 32 ReLU units and a sigmoid output (Driving).
* :class:`DNDNetwork` — for very rare failures (Humanoid): a kNN classifier in a learned embedding.
  Each point is embedded into 16 dimensions; a query retrieves its K = 32 nearest memory points,
  weighs them with a Gaussian kernel ``w_i = exp(-‖e(u) - e(u_i)‖² / 2)`` and predicts
  ``(b + Σ_{y_i=1} w_i) / (2b + Σ_i w_i)`` with a learned pseudo-count ``b > 0``, so a query far
  from all memory points gets ≈ 1/2 (Pritzel et al., 2017, simplified).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

#: Size (in elements) of one query-by-memory distance block in the kNN search: 8 MiB in float32, which
#: stays in cache and measured fastest here (16 queries × 10⁵ keys ≈ 80 ms of CPU per 256 queries).
KNN_CHUNK_ELEMENTS = 2**21


class MLPNetwork(nn.Module):
    """A ReLU MLP with one logit output: ``forward`` gives logits, :meth:`probability` sigmoids them."""

    def __init__(self, input_dim: int, hidden_sizes: Sequence[int] = (32, 32, 32, 32)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = input_dim
        for size in hidden_sizes:
            layers += [nn.Linear(width, size), nn.ReLU()]
            width = size
        layers.append(nn.Linear(width, 1))
        self.layers = nn.Sequential(*layers)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """Failure logits of shape (N,) for standardised inputs of shape (N, input_dim)."""
        return self.layers(inputs).squeeze(-1)

    def probability(self, inputs: torch.Tensor) -> torch.Tensor:
        """Failure probabilities of shape (N,)."""
        return torch.sigmoid(self.forward(inputs))


def nearest_neighbours(
    queries: torch.Tensor,
    keys: torch.Tensor,
    k: int,
    exclude: torch.Tensor | None = None,
    chunk_elements: int = KNN_CHUNK_ELEMENTS,
) -> torch.Tensor:
    """Return the indices (N, k) of the ``k`` keys nearest (Euclidean) to each query, nearest first.

    Exact brute force in query chunks, so memory stays below ``chunk_elements`` floats whatever the
    number of keys; at 16 dimensions this is one matrix product and one ``topk`` per chunk.

    Args:
        queries: (N, E) query embeddings.
        keys: (M, E) memory embeddings, with M > k (M > k + 1 with ``exclude``).
        k: how many neighbours to return.
        exclude: optional (N,) key index per query that must not be returned (the query itself,
            when the queries are memory points).
        chunk_elements: bound on the size of one query-by-key distance block.

    """
    key_sq = (keys * keys).sum(1)
    chunk = max(1, chunk_elements // max(1, keys.shape[0]))
    out = []
    for start in range(0, queries.shape[0], chunk):
        q = queries[start : start + chunk]
        # ‖q‖² is constant per row and does not change the ranking, so it is left out.
        d2 = torch.addmm(key_sq, q, keys.T, alpha=-2.0)
        if exclude is not None:
            d2[torch.arange(q.shape[0], device=q.device), exclude[start : start + chunk]] = torch.inf
        out.append(torch.topk(d2, k, dim=1, largest=False, sorted=True).indices)
    return torch.cat(out) if out else torch.empty(0, k, dtype=torch.long, device=queries.device)


class DNDNetwork(nn.Module):
    """The simplified Differentiable Neural Dictionary of Uesato et al. (2019), Appendix E.1.

    The memory is the training set: standardised inputs ``memory_inputs`` (M, input_dim) and labels
    ``memory_labels`` (M,), buffers saved with the weights. The embedding ``e`` is a 1-hidden-layer
    ReLU MLP into ``embedding_dim`` dimensions.

    Neighbour search needs every memory point embedded. Training keeps a copy of the memory's
    embeddings, refreshed every few steps by the trainer (:meth:`refresh_memory_embeddings`), and
    uses it only to *choose* each query's K neighbours; the kernel weights are then computed from
    the neighbours' embeddings under the current network, so gradients reach both ends of every
    pair (:meth:`forward`). At prediction time the copy is computed once from the final network.
    """

    memory_inputs: torch.Tensor
    memory_labels: torch.Tensor

    def __init__(
        self,
        input_dim: int,
        memory_inputs: torch.Tensor,
        memory_labels: torch.Tensor,
        embedding_dim: int = 16,
        hidden_size: int = 64,
        n_neighbors: int = 32,
        pseudo_count: float = 1.0,
    ) -> None:
        super().__init__()
        if memory_inputs.ndim != 2 or memory_inputs.shape[1] != input_dim:
            raise ValueError(f"memory_inputs must have shape (M, {input_dim}), got {tuple(memory_inputs.shape)}")
        if memory_labels.shape != memory_inputs.shape[:1]:
            raise ValueError(
                f"memory_labels must have shape ({memory_inputs.shape[0]},), got {tuple(memory_labels.shape)}"
            )
        if memory_inputs.shape[0] < 2:
            raise ValueError(f"a DND needs at least 2 memory points, got {memory_inputs.shape[0]}")
        self.n_neighbors = n_neighbors
        self.embed = nn.Sequential(nn.Linear(input_dim, hidden_size), nn.ReLU(), nn.Linear(hidden_size, embedding_dim))
        # b = softplus(raw) + 1e-6 keeps the pseudo-count strictly positive.
        self.raw_pseudo_count = nn.Parameter(torch.tensor(float(pseudo_count)).expm1().log())
        self.register_buffer("memory_inputs", memory_inputs.to(torch.float32).contiguous())
        self.register_buffer("memory_labels", memory_labels.to(torch.float32).contiguous())
        self._memory_embeddings: torch.Tensor | None = None

    @property
    def pseudo_count(self) -> torch.Tensor:
        """The learned pseudo-count b > 0."""
        return F.softplus(self.raw_pseudo_count) + 1e-6

    @property
    def memory_size(self) -> int:
        return int(self.memory_inputs.shape[0])

    def neighbours_for(self, exclude_self: bool) -> int:
        """Return the K actually used: ``n_neighbors``, capped by the memory size."""
        return min(self.n_neighbors, self.memory_size - (1 if exclude_self else 0))

    @torch.no_grad()
    def refresh_memory_embeddings(self, chunk: int = 65536) -> torch.Tensor:
        """Embed the whole memory with the current network and keep the result for neighbour search."""
        parts = [self.embed(self.memory_inputs[i : i + chunk]) for i in range(0, self.memory_size, chunk)]
        self._memory_embeddings = torch.cat(parts)
        return self._memory_embeddings

    def forget_memory_embeddings(self) -> None:
        """Drop the kept memory embeddings (after the weights or the device change)."""
        self._memory_embeddings = None

    def memory_embeddings(self) -> torch.Tensor:
        """Return the kept memory embeddings, computed first if there are none."""
        if self._memory_embeddings is None:
            return self.refresh_memory_embeddings()
        return self._memory_embeddings

    def _apply(self, fn, recurse=True):  # type: ignore[no-untyped-def]
        # .to(device) / .float() etc. invalidate the kept embeddings.
        self._memory_embeddings = None
        return super()._apply(fn, recurse)

    def _combine(
        self, query_embeddings: torch.Tensor, neighbour_embeddings: torch.Tensor, labels: torch.Tensor
    ) -> torch.Tensor:
        """(b + Σ_{y=1} w) / (2b + Σ w) for (N, E) queries, (N, K, E) neighbours, (N, K) labels."""
        d2 = (query_embeddings.unsqueeze(1) - neighbour_embeddings).square().sum(-1)
        w = torch.exp(-0.5 * d2)
        b = self.pseudo_count
        return (b + (w * labels).sum(-1)) / (2.0 * b + w.sum(-1))

    def forward(self, memory_index: torch.Tensor) -> torch.Tensor:
        """Training-mode probabilities (N,) of memory points ``memory_index``, each excluded from its neighbours.

        Neighbours are chosen with the kept memory embeddings (see :meth:`refresh_memory_embeddings`)
        and weighted with the current network, so the result is differentiable in all parameters.
        """
        keys = self.memory_embeddings()
        k = self.neighbours_for(exclude_self=True)
        with torch.no_grad():
            nbr = nearest_neighbours(keys[memory_index], keys, k, exclude=memory_index)
        query_emb = self.embed(self.memory_inputs[memory_index])
        nbr_emb = self.embed(self.memory_inputs[nbr.reshape(-1)]).reshape(*nbr.shape, -1)
        return self._combine(query_emb, nbr_emb, self.memory_labels[nbr])

    @torch.no_grad()
    def probability(self, inputs: torch.Tensor, exclude: torch.Tensor | None = None) -> torch.Tensor:
        """Failure probabilities (N,) for standardised inputs (N, input_dim) against the whole memory.

        Args:
            inputs: standardised queries.
            exclude: optional (N,) memory index per query to leave out of its neighbours (for
                queries that are memory points, to see what the model predicts without their own label).

        """
        keys = self.memory_embeddings()
        query_emb = self.embed(inputs)
        nbr = nearest_neighbours(query_emb, keys, self.neighbours_for(exclude is not None), exclude=exclude)
        return self._combine(query_emb, keys[nbr], self.memory_labels[nbr])
