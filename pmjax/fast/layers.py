"""A drop-in for nnx.Linear on XLA:CPU (same leaves, same sums).

`RowsLinear`: nnx.Linear applied to its input flattened to rows, (..., in) -> (R, in) ->
(..., out). Autodiff of the product on a (B, L, in) input contracts two axes, B and L, of both
operands for the weight gradient, and XLA:CPU then fused a transposed copy of the cotangent
into the elementwise fusion that produces it; on rows it is one (in, R) x (R, out) product
(docs/PERFORMANCE.md item 23).
"""

from __future__ import annotations

from flax import nnx

__all__ = ["RowsLinear"]


class RowsLinear(nnx.Linear):
    def __call__(self, inputs, out_sharding=None):
        if inputs.ndim <= 2:
            return super().__call__(inputs, out_sharding)
        y = super().__call__(inputs.reshape(-1, inputs.shape[-1]), out_sharding)
        return y.reshape(*inputs.shape[:-1], y.shape[-1])

