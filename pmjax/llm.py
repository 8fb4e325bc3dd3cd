"""The frozen LLM block (PANGU_LAYER.md 2.6): decoder layers without RoPE or causal mask.

Shape letters: B batch, S tokens, H hidden (llm.hidden_size). Every array here is a
`pmjax.layers.Frozen` variable, never an nnx.Param: no gradient and no optimizer state.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from pmcore.config import LLMConfig
from pmcore.llm_weights import LLMWeightsError, expected_llm_shapes
from pmjax.host import emulated_bf16_warning
from pmjax.layers import Attention, Frozen, linear

__all__ = ["RMSNorm", "SwiGLU", "DecoderLayer", "LLMStack", "load_llm_tensors"]


class RMSNorm(nnx.Module):
    """y = scale * x * rsqrt(mean(x^2) + eps), statistics in float32 (float64 inputs: float64).
    Leaf `scale` (Frozen)."""

    def __init__(self, dim: int, eps: float):
        self.scale = Frozen(jnp.asarray(np.ones((dim,), np.float32)))
        self.eps = eps

    def __call__(self, x):
        x32 = x.astype(jnp.promote_types(x.dtype, jnp.float32))
        xn = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + self.eps)
        return self.scale[...].astype(x.dtype) * xn.astype(x.dtype)


class SwiGLU(nnx.Module):
    """down(silu(gate x) * up x), no biases. (..., H) -> (..., H)."""

    def __init__(self, hidden: int, intermediate: int, *, rngs: nnx.Rngs):
        self.gate_proj = linear(hidden, intermediate, bias=False, init="zeros", rngs=rngs)
        self.up_proj = linear(hidden, intermediate, bias=False, init="zeros", rngs=rngs)
        self.down_proj = linear(intermediate, hidden, bias=False, init="zeros", rngs=rngs)

    def __call__(self, x):
        return self.down_proj(jax.nn.silu(self.gate_proj(x)) * self.up_proj(x))


class DecoderLayer(nnx.Module):
    """h = x + attn(in_norm x); out = h + mlp(post_norm h). (B, S, H) -> (B, S, H)."""

    def __init__(self, cfg: LLMConfig, *, rngs: nnx.Rngs):
        H = cfg.hidden_size
        self.input_layernorm = RMSNorm(H, cfg.rms_eps)
        self.self_attn = Attention(H, cfg.num_heads, cfg.num_kv_heads, bias=cfg.bias,
                                   head_dim=cfg.head_dim, qkv_init="zeros", out_init="zeros",
                                   rngs=rngs)
        self.post_attention_layernorm = RMSNorm(H, cfg.rms_eps)
        self.mlp = SwiGLU(H, cfg.intermediate_size, rngs=rngs)

    def __call__(self, x, kv_valid=None, n_query=None):
        """n_query: only the first n_query tokens are computed as queries (all are keys);
        returns (B, n_query, H) then."""
        n = self.input_layernorm(x)
        if n_query is None:
            h = x + self.self_attn(n, kv_valid=kv_valid)
        else:
            h = x[:, :n_query] + self.self_attn(n[:, :n_query], n, kv_valid=kv_valid)
        return h + self.mlp(self.post_attention_layernorm(h))


class LLMStack(nnx.Module):
    """layers[j] then the unit RMSNorm `norm` (scale fixed at ones), every array Frozen.

    Arrays start at zero (unit norms); load real or random values with `load_tensors`.
    `compute_dtype` bfloat16 casts activations and weights for the layers; output is float32
    (float64 for float64 inputs and arrays, as `parity check --precision float64` runs it).
    Its fast drop-in, on packed real tokens (llm.pack_tokens), is pmjax.fast.llm.fast_llm.
    """

    def __init__(self, cfg: LLMConfig, *, rngs: nnx.Rngs):
        self.layers = nnx.List([DecoderLayer(cfg, rngs=rngs) for _ in cfg.layers])
        self.norm = RMSNorm(cfg.hidden_size, cfg.rms_eps)
        # where the frozen weights come from is not part of the program: jit caches key on the
        # module graph, so models that differ only in their weights' source share compiles
        self.cfg = dataclasses.replace(cfg, weights="", allow_random=False)
        self.compute_dtype = cfg.compute_dtype
        _freeze_all(self)
        if cfg.compute_dtype == "bfloat16":
            emulated_bf16_warning(jax.default_backend())

    def __call__(self, x, kv_valid=None, taps: dict | None = None, n_query: int | None = None):
        """x (B, S, H), kv_valid (B, S) -> (B, S, H). n_query: only the outputs of the first
        n_query tokens are read (the agents, when the sub-scene's memory is not needed): the
        last layer computes those as queries, every token stays a key, rows >= n_query are 0."""
        low, out = self.low_precision(), jnp.promote_types(x.dtype, jnp.float32)
        x = x.astype(jnp.bfloat16) if self.compute_dtype == "bfloat16" else x
        S, last = x.shape[1], len(low.layers) - 1
        for j, layer in enumerate(low.layers):
            x = layer(x, kv_valid=kv_valid, n_query=n_query if j == last else None)
            if taps is not None:
                taps[f"llm.layers.{j}"] = x.astype(out)
        if n_query is not None:
            x = jnp.concatenate([x, jnp.zeros((x.shape[0], S - n_query, x.shape[2]), x.dtype)], 1)
        return low.norm(x.astype(out)).astype(out)

    def low_precision(self) -> "LLMStack":
        """The stack itself, or with compute_dtype bfloat16 a copy with bfloat16 arrays."""
        if self.compute_dtype != "bfloat16":
            return self
        graphdef, state = nnx.split(self)
        return nnx.merge(graphdef, jax.tree.map(lambda a: a.astype(jnp.bfloat16), state))

    def load_tensors(self, tensors: dict, where: str = "llm_tensors") -> None:
        """`load_llm_tensors(self, tensors, where=where)`."""
        load_llm_tensors(self, tensors, where=where)


def _freeze_all(module: nnx.Module) -> None:
    for _, sub in nnx.iter_modules(module):
        for name, val in list(vars(sub).items()):
            if isinstance(val, nnx.Param):
                setattr(sub, name, Frozen(val.get_value()))


# file key suffix -> (attribute path under layers[j], transpose)
def _leaf(layer: DecoderLayer, key: str):
    mod_name, rest = key.split(".", 1)            # e.g. self_attn, q_proj.weight
    mod = getattr(layer, mod_name)
    if mod_name.endswith("layernorm"):
        return mod, "scale", False
    sub, kind = rest.split(".")
    lin = getattr(mod, sub)
    return lin, ("kernel" if kind == "weight" else "bias"), kind == "weight"


def load_llm_tensors(stack: LLMStack, tensors: dict[str, np.ndarray], cfg: LLMConfig | None = None,
                     where: str = "llm_tensors") -> None:
    """Assigns the weights-file tensors (pmcore.llm_weights layout) to the Frozen arrays,
    transposing Linear weights (out, in) -> kernel (in, out). Every key checked exactly once.
    cfg: the stack's LLMConfig (default: its own). The fast paths' copies of the kernels follow
    (pmjax.fast.refresh)."""
    want = expected_llm_shapes(cfg or stack.cfg)
    missing, extra = sorted(set(want) - set(tensors)), sorted(set(tensors) - set(want))
    if missing or extra:
        raise LLMWeightsError(f"{where}: missing tensors {missing}; unexpected tensors {extra}")
    for key, shape in want.items():
        t = np.asarray(tensors[key])
        if tuple(t.shape) != shape:
            raise LLMWeightsError(f"{where}: {key} has shape {t.shape}, expected {shape}")
        _, j, suffix = key.split(".", 2)
        owner, attr, transpose = _leaf(stack.layers[int(j)], suffix)
        value = jnp.asarray(t.T if transpose else t, jnp.float32)
        var = getattr(owner, attr)
        if tuple(var[...].shape) != value.shape:
            raise LLMWeightsError(f"{where}: {key} maps to shape {var[...].shape}, got {value.shape}")
        var[...] = value
    from pmjax.fast import refresh

    refresh(stack)   # the fast paths' copies derived from the kernels, where there are any
