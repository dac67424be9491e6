"""Query aggregation: ``m`` decoder queries per object, concatenated into one object embedding.

:class:`QueryAggregation` is the one owner of ``m`` (``PoseHeadConfig.aggregation``): the model
asks it how many queries to run and how to pool their reference points, the heads ask it how
wide an object embedding is.
"""

from __future__ import annotations

from torch import Tensor, nn

__all__ = ["QueryAggregation"]


class QueryAggregation(nn.Module):
    """Concatenate each group of ``m`` consecutive query embeddings into one object embedding.

    ``(..., N·m, d) → (..., N, m·d)``: object ``i`` is the concatenation of queries
    ``i·m, …, i·m + m − 1``. With ``m = 1`` it is the identity.
    """

    def __init__(self, m: int) -> None:
        super().__init__()
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"aggregation m must be an int >= 1, got {m!r}")
        self.m = m

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() < 2 or x.shape[-2] % self.m:
            raise ValueError(
                f"expected (..., N*m, d) with the query count divisible by m={self.m}, got {tuple(x.shape)}"
            )
        return x.reshape(*x.shape[:-2], x.shape[-2] // self.m, self.m * x.shape[-1])

    def num_queries(self, num_objects: int) -> int:
        """Decoder queries ``N·m`` for ``num_objects`` objects."""
        return num_objects * self.m

    def out_dim(self, d: int) -> int:
        """Width ``m·d`` of an object embedding made of ``m`` queries of width ``d``."""
        return self.m * d

    def mean(self, x: Tensor) -> Tensor:
        """``(B, N·m, k) → (B, N, k)``: the mean over each object's ``m`` queries (e.g. of
        their reference points: the object's anchor)."""
        return x.unflatten(1, (-1, self.m)).mean(2)

    def extra_repr(self) -> str:
        return f"m={self.m}"
