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

Shape letters: B batch, S tokens per scene, T packed tokens, Tq packed queries, H hidden.
"""

from __future__ import annotations

import torch

from .rows import Rows, pack, pack_plan, unpack

__all__ = ["fast_llm"]


def _packed_layer(layer, h, kv_valid, rows, queries):
    """DecoderLayer `layer` on packed rows: h (T, H) at the grid slots `rows` (Rows) of the
    (B, S) grid `kv_valid`. queries: None (every row's output is wanted) or (picks (Tq,) rows of
    h, their Rows). Returns (Tq, H)."""
    B, S = kv_valid.shape
    attn = layer.self_attn
    picks, q_rows = (None, rows) if queries is None else queries
    n = layer.input_layernorm(h)                                              # (T, H)
    n_q, h_q = (n, h) if picks is None else (n.index_select(0, picks), h.index_select(0, picks))
    q = unpack(attn.q_proj(n_q), q_rows.scatter, B, S)                        # (B, S, Hq*Dh)
    k = unpack(attn.k_proj(n), rows.scatter, B, S)                            # (B, S, Hkv*Dh)
    v = unpack(attn.v_proj(n), rows.scatter, B, S)
    o = pack(attn.attend(q, k, v, kv_valid=kv_valid), q_rows.gather)          # (Tq, Hq*Dh)
    x = h_q + attn.out_proj(o)
    return x + layer.mlp(layer.post_attention_layernorm(x))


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
