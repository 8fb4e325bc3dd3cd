"""The frozen block on packed real tokens (llm.pack_tokens): a drop-in for
`LLMStack.forward(x, kv_valid, taps, n_query)` that computes the same values on every real token
(tests/test_fast_paths.py) with the stack's own modules.

The T real tokens of the whole batch are gathered into one (T, H) matrix, so the norms, the
projections and the MLP (98 % of the FLOPs) run on real tokens only; attention runs within each
scene on the (B, S) grid (`Attention.attend` on the scattered q, k, v: B * S^2 score pairs rather
than the T^2 of a segment mask over the packed rows). Padded positions of the result are zero.
n_query: the last layer computes only the first n_query tokens of each scene as queries (the
agents, when a sub-scene's memory is not needed); every real token stays a key.
bucketed (model.pack_buckets): the packed rows, and the last layer's query rows, padded to the
smallest of `pmcore.batching.pack_sizes(B * S)` that holds them (pmjax's sizes); the padding
rows read grid slot 0 and are written to a slot past the grid, which `unpack` drops.
Few-row products without gradient in float32 on a CPU with oneDNN (batch-1 inference: ~88
tokens a frame, ~27 agent queries in the last one) take oneDNN's product on the weight
pre-packed in its blocked layout (`linear`), which beats MKL's sgemm there
(docs/PERFORMANCE.md, item 16); training, larger batches and bfloat16 run the module itself.

Shape letters: B batch, S tokens per scene, T packed tokens, Tq packed queries, H hidden.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .rows import Rows, pack, pack_plan, unpack

__all__ = ["fast_llm", "linear", "PREPACK_MAX_ROWS"]

PREPACK_MAX_ROWS = 128   # `linear` takes the pre-packed product up to this many rows


def _prepack_available() -> bool:
    ops = torch.ops.mkldnn
    return bool(torch.backends.mkldnn.is_available() and hasattr(ops, "_linear_pointwise")
                and hasattr(ops, "_reorder_linear_weight"))


def linear(mod, x: torch.Tensor) -> torch.Tensor:
    """`mod(x)` for a frozen nn.Linear. Without gradient, in float32 outside autocast, on a
    CPU with oneDNN and at most PREPACK_MAX_ROWS rows: oneDNN's product on the weight packed
    once in its blocked layout (kept on the module, packed again when the weight changes);
    the same values to float32 rounding."""
    if (torch.is_grad_enabled() and x.requires_grad) or x.device.type != "cpu" or \
            x.dtype != torch.float32 or mod.weight.dtype != torch.float32 or \
            torch.is_autocast_enabled("cpu") or x.numel() > PREPACK_MAX_ROWS * x.shape[-1] or \
            not _prepack_available():
        return mod(x)
    w = mod.weight
    key = (w.data_ptr(), w._version)
    cached = mod.__dict__.get("_prepacked")
    if cached is None or cached[0] != key:
        cached = (key, torch.ops.mkldnn._reorder_linear_weight(w.detach(), None))
        mod.__dict__["_prepacked"] = cached
    return torch.ops.mkldnn._linear_pointwise(x, cached[1], mod.bias, "none", [], "")


def _packed_layer(layer, h, kv_valid, rows, queries):
    """DecoderLayer `layer` on packed rows: h (T, H) at the grid slots `rows` (Rows) of the
    (B, S) grid `kv_valid`. queries: None (every row's output is wanted) or (picks (Tq,) rows of
    h, their Rows). Returns (Tq, H)."""
    B, S = kv_valid.shape
    attn = layer.self_attn
    picks, q_rows = (None, rows) if queries is None else queries
    n = layer.input_layernorm(h)                                              # (T, H)
    n_q, h_q = (n, h) if picks is None else (n.index_select(0, picks), h.index_select(0, picks))
    q = unpack(linear(attn.q_proj, n_q), q_rows.scatter, B, S)                # (B, S, Hq*Dh)
    k = unpack(linear(attn.k_proj, n), rows.scatter, B, S)                    # (B, S, Hkv*Dh)
    v = unpack(linear(attn.v_proj, n), rows.scatter, B, S)
    o = pack(attn.attend(q, k, v, kv_valid=kv_valid), q_rows.gather)          # (Tq, Hq*Dh)
    x = h_q + linear(attn.out_proj, o)
    m, n2 = layer.mlp, layer.post_attention_layernorm(x)                      # SwiGLU
    return x + linear(m.down_proj, F.silu(linear(m.gate_proj, n2)) * linear(m.up_proj, n2))


def fast_llm(stack, x: torch.Tensor, kv_valid: torch.Tensor | None = None,
             taps: dict | None = None, n_query: int | None = None,
             bucketed: bool = False) -> torch.Tensor:
    """`stack(x, kv_valid, taps, n_query)` (an LLMStack) on packed rows: x (B, S, H), kv_valid
    (B, S) -> (B, S, H), zero at padded slots (and, with n_query, at slots >= n_query)."""
    B, S, _ = x.shape
    if kv_valid is None:
        kv_valid = torch.ones(B, S, dtype=torch.bool, device=x.device)
    index = pack_plan(kv_valid)
    rows = Rows(index, B * S, bucketed)
    h = pack(x, rows.gather)                                                  # (T, H)
    out, queries, last = rows, None, len(stack.layers) - 1
    for j, layer in enumerate(stack.layers):
        if n_query is not None and j == last:
            wanted = torch.zeros_like(kv_valid)
            wanted[:, :n_query] = True
            picks = wanted.reshape(-1).index_select(0, index).nonzero().squeeze(1)   # (Tq,)
            queries = rows.subset(picks)
            out = queries[1]
        h = _packed_layer(layer, h, kv_valid, rows, queries)
        if taps is not None:
            taps[f"llm.layers.{j}"] = unpack(h, out.scatter, B, S)
    return unpack(stack.norm(h), out.scatter, B, S)
