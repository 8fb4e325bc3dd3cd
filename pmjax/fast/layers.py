"""Drop-ins for pmjax.layers' nnx.Linear and Conv1d on XLA:CPU (same leaves, same sums).

- `RowsLinear`: nnx.Linear applied to its input flattened to rows, (..., in) -> (R, in) ->
  (..., out). Autodiff of the product on a (B, L, in) input contracts two axes, B and L, of
  both operands for the weight gradient, and XLA:CPU then fused a transposed copy of the
  cotangent into the elementwise fusion that produces it; on rows it is one (in, R) x (R, out)
  product (docs/PERFORMANCE.md item 23).
- `Im2colConv1d`: the K shifted (strided) slices concatenated to (B, L', K*I) and one product of
  its rows with the (K*I, O) kernel, instead of lax.conv_general_dilated, whose kernel- and
  input-gradient convolutions are slow on XLA:CPU (docs/PERFORMANCE.md, "pmjax step profile").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from pmjax.layers import Conv1d

__all__ = ["RowsLinear", "Im2colConv1d"]


class RowsLinear(nnx.Linear):
    def __call__(self, inputs, out_sharding=None):
        if inputs.ndim <= 2:
            return super().__call__(inputs, out_sharding)
        y = super().__call__(inputs.reshape(-1, inputs.shape[-1]), out_sharding)
        return y.reshape(*inputs.shape[:-1], y.shape[-1])


class Im2colConv1d(Conv1d):
    def __call__(self, x):
        (K,), (s,), ((p, _),) = self.kernel_size, self.strides, self.padding
        w = self.kernel[...]
        out_len = (x.shape[1] + 2 * p - K) // s + 1
        xp = jnp.pad(x, ((0, 0), (p, p), (0, 0)))
        cols = jnp.concatenate([xp[:, k:k + s * (out_len - 1) + 1:s] for k in range(K)], -1)
        y = jnp.dot(cols.reshape(-1, cols.shape[-1]), w.reshape(K * w.shape[1], w.shape[2]),
                    precision=jax.lax.Precision.HIGHEST).reshape(x.shape[0], out_len, -1)
        return y + self.bias[...] if self.bias is not None else y
