"""Decoder heads (UPSTREAM_SPEC B.7). Shape letters: B, K modes, F future steps, D width."""

from __future__ import annotations

import jax
from flax import nnx

from pmjax.layers import linear

__all__ = ["PredictionHead", "MultimodalDecoder", "DensePredictor"]


class PredictionHead(nnx.Module):
    """fc1 -> ReLU -> fc2 -> ReLU -> fc3: (..., D) -> (..., out). init (pmjax only): the
    `pmjax.layers.linear` init of its layers."""

    def __init__(self, dim: int, out: int, *, init: str = "xavier", rngs: nnx.Rngs):
        self.fc1 = linear(dim, 256, init=init, rngs=rngs)
        self.fc2 = linear(256, 128, init=init, rngs=rngs)
        self.fc3 = linear(128, out, init=init, rngs=rngs)

    def __call__(self, x):
        return self.fc3(jax.nn.relu(self.fc2(jax.nn.relu(self.fc1(x)))))


class MultimodalDecoder(nnx.Module):
    """Focal token (B, D) -> x_mode (B, K, D), y_hat (B, K, F, 2), pi logits (B, K)."""

    def __init__(self, dim: int, num_modes: int, future_steps: int, *, rngs: nnx.Rngs):
        self.multimodal_proj = linear(dim, num_modes * dim, rngs=rngs)
        self.loc = PredictionHead(dim, future_steps * 2, rngs=rngs)
        self.pi = PredictionHead(dim, 1, rngs=rngs)
        self.num_modes, self.future_steps = num_modes, future_steps

    def __call__(self, x):
        B, D = x.shape
        x_mode = self.multimodal_proj(x).reshape(B, self.num_modes, D)           # (B, K, D)
        y_hat = self.loc(x_mode).reshape(B, self.num_modes, self.future_steps, 2)  # (B, K, F, 2)
        pi = self.pi(x_mode)[..., 0]                                             # (B, K)
        return x_mode, y_hat, pi


class DensePredictor(nnx.Module):
    """fc1 -> ReLU -> fc2 on the other agents' tokens: (B, N-1, D) -> (B, N-1, F, 2)."""

    def __init__(self, dim: int, future_steps: int, *, rngs: nnx.Rngs):
        self.fc1 = linear(dim, 256, rngs=rngs)
        self.fc2 = linear(256, future_steps * 2, rngs=rngs)
        self.future_steps = future_steps

    def __call__(self, x):
        B, n, _ = x.shape
        return self.fc2(jax.nn.relu(self.fc1(x))).reshape(B, n, self.future_steps, 2)
