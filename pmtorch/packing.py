"""A fast forward of the frozen LLM block: token packing, GQA without repeated K/V, weights
cast once for bfloat16.

`fast_llm(stack, x, kv_valid, pack=True)` computes what `LLMStack(x, kv_valid)` computes on the
real tokens (padded positions of the result are zero when packing):
- pack=True: the T real tokens of the whole batch are gathered into one (T, H) matrix, so the
  projections and the MLP (98 % of the FLOPs) run on real tokens only; attention runs within
  each scene on the (B, S) grid (q, k, v scattered back, B * S^2 score pairs rather than the
  T^2 of a segment mask over the packed rows).
- bucketed rows (`bucketed_rows`: on an Ascend NPU, which compiles its kernels per shape;
  `PM_PACK_BUCKETS=1` / `0` forces it on / off): the T rows are padded to the smallest of
  `pmcore.batching.pack_sizes(B * S)` that holds them (pmjax's sizes), and the last layer's
  query rows likewise, so a (B, S) grid meets at most PACK_BUCKETS row counts. The padding
  rows read grid slot 0 and are written to a slot past the grid, which `unpack` drops: the
  same values and gradients.
- pack=False: the padded (B, S, H) grid, key-padding masked, for comparison.
- GQA: q is viewed as (B, Hkv, r, S, Dh) and scored against k (B, Hkv, S, Dh) by einsum;
  K/V are never repeated.
- compute_dtype "bfloat16": the frozen matrices are cast once and cached on the stack (the
  cache follows each weight's version counter); matmul inputs and outputs are bfloat16 as under
  torch.autocast, the residual stream, norms and softmax stay float32.
- On CPU with oneDNN (`prepack_available`), the frozen matrices in bfloat16 are also kept
  pre-packed in oneDNN's blocked layout, W for the forward and W^T for the input gradient
  (`FrozenMatrix`), so a product does not re-layout the weight on every call: the products
  alone run 1.2-1.7x faster at the 27-160 rows of batch-1 inference and of the last frame,
  the same at 640 rows; in the whole model the gain is within this machine's noise
  (docs/PERFORMANCE.md, item 14). The same values: oneDNN computes the plain bfloat16
  `F.linear` too. `PM_PREPACK=0` turns it off.
- In float32 the frozen matrices are pre-packed for the forward too (`FrozenMatrix(w,
  grad=False)`), used only without gradient at no more than FP32_PACKED_MAX_ROWS rows (batch-1
  inference: ~88 tokens a frame, the last frame's ~27 agent queries), where oneDNN's packed
  product beats MKL's sgemm (1.6-1.8x at 27 rows, 1.04-1.28x at 88, none from ~160 rows on:
  docs/PERFORMANCE.md, item 16); training and larger batches keep MKL through `F.linear`.

Shape letters: B batch, S tokens per scene, T packed tokens, H hidden, Hq / Hkv query / key-value
heads, r = Hq / Hkv, Dh head dim.
"""

from __future__ import annotations

import os

import torch
import torch.nn.functional as F

from pmcore.batching import pack_size

__all__ = ["pack_plan", "pack", "unpack", "bucketed_rows", "Rows", "fast_llm", "cast_weights",
           "FrozenMatrix", "lin", "prepack_available"]

_MATRICES = ("q", "k", "v", "o", "gate", "up", "down")
# float32: the pre-packed forward is used up to this many rows (the products' rows: tokens)
FP32_PACKED_MAX_ROWS = 128


def pack_plan(kv_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """kv_valid (B, S) bool -> index (T,) into the flattened (B*S) grid, segment (T,) scene id."""
    S = kv_valid.shape[1]
    index = kv_valid.reshape(-1).nonzero().squeeze(1)                  # (T,)
    return index, torch.div(index, S, rounding_mode="floor")


def pack(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x (B, S, H) -> (T, H), the rows `index` of the flattened grid."""
    return x.reshape(-1, x.shape[-1]).index_select(0, index)


def unpack(y: torch.Tensor, index: torch.Tensor, B: int, S: int) -> torch.Tensor:
    """y (T, H) -> (B, S, H) with y at `index` and zeros elsewhere (differentiable). Rows whose
    index is B * S (padding rows, `Rows`) are dropped."""
    out = y.new_zeros(B * S + 1, y.shape[-1])
    return out.index_copy(0, index, y)[:B * S].view(B, S, -1)


def bucketed_rows(device: torch.device) -> bool:
    """Whether fast_llm pads its packed rows to bucketed counts: PM_PACK_BUCKETS "1" / "0" if
    set, else on an Ascend NPU only (elsewhere the exact count costs nothing)."""
    env = os.environ.get("PM_PACK_BUCKETS")
    if env in ("0", "1"):
        return env == "1"
    return device.type == "npu"


class Rows:
    """Packed rows of a (B, S) grid of `total` slots: `gather` (rows,) reads the grid (padding
    rows read slot 0), `scatter` (rows,) writes it (padding rows write slot `total`, which
    `unpack` drops). bucketed: the T real rows padded to `pack_size(T, total)`; otherwise both
    are the exact index (T,)."""

    def __init__(self, index: torch.Tensor, total: int, bucketed: bool = False):
        pad = pack_size(index.numel(), total) - index.numel() if bucketed else 0
        self.gather = torch.cat([index, index.new_zeros(pad)]) if pad else index
        self.scatter = torch.cat([index, index.new_full((pad,), total)]) if pad else index
        self.total, self.bucketed = total, bucketed

    def subset(self, picks: torch.Tensor):
        """picks (Tq,): positions among the real rows. Returns (picks, padded with position 0
        as the subset's rows are, to select packed rows; the subset's Rows on the grid)."""
        sub = Rows(self.gather.index_select(0, picks), self.total, self.bucketed)
        pad = sub.gather.numel() - picks.numel()
        return (torch.cat([picks, picks.new_zeros(pad)]) if pad else picks), sub


def prepack_available(device: torch.device, dtype: torch.dtype) -> bool:
    """Whether the frozen matrices are kept pre-packed for oneDNN: CPU, the private mkldnn ops
    present (they are in every CPU build of torch 2.x with oneDNN), PM_PREPACK not "0", and
    for bfloat16 oneDNN's bfloat16 kernels (AMX / AVX-512 BF16). float32 packs only the
    forward, for few-row products without gradient (`lin`)."""
    if device.type != "cpu" or dtype not in (torch.bfloat16, torch.float32) or \
            os.environ.get("PM_PREPACK") == "0":
        return False
    ops = torch.ops.mkldnn
    if not (torch.backends.mkldnn.is_available() and hasattr(ops, "_linear_pointwise")
            and hasattr(ops, "_reorder_linear_weight")):
        return False
    return dtype == torch.float32 or bool(ops._is_mkldnn_bf16_supported())


class _PackedLinear(torch.autograd.Function):
    """y = x W^T + b with W pre-packed; the input gradient g W uses the pre-packed W^T. W and b
    are frozen: no gradient for them."""

    @staticmethod
    def forward(ctx, x, fwd, bwd, bias):
        ctx.bwd = bwd
        return torch.ops.mkldnn._linear_pointwise(x, fwd, bias, "none", [], "")

    @staticmethod
    def backward(ctx, g):
        return torch.ops.mkldnn._linear_pointwise(g, ctx.bwd, None, "none", [], ""), None, None, None


class FrozenMatrix:
    """A frozen (out, in) weight `w` for `lin`, with its oneDNN pre-packed forms: `fwd` packs
    w (x -> x w^T), on first use; `bwd` packs w^T (the input gradient g -> g w). grad=False
    (float32): `bwd` is None, and a training run, which never takes the packed forward, holds no
    packed copy."""

    def __init__(self, w: torch.Tensor, grad: bool = True):
        self.w = w
        self._fwd = None
        self.bwd = torch.ops.mkldnn._reorder_linear_weight(w.t().contiguous(), None) if grad else None

    @property
    def fwd(self) -> torch.Tensor:
        if self._fwd is None:
            self._fwd = torch.ops.mkldnn._reorder_linear_weight(self.w, None)
        return self._fwd


def lin(x: torch.Tensor, w, bias: torch.Tensor | None = None) -> torch.Tensor:
    """F.linear(x, w, bias) for a plain weight or a FrozenMatrix. A forward-only FrozenMatrix
    (float32) takes the packed product only without gradient and at no more than
    FP32_PACKED_MAX_ROWS rows; otherwise F.linear on its plain weight."""
    if not isinstance(w, FrozenMatrix):
        return F.linear(x, w, bias)
    grad = x.requires_grad and torch.is_grad_enabled()
    if w.bwd is None:
        if grad or x.numel() > FP32_PACKED_MAX_ROWS * x.shape[-1]:
            return F.linear(x, w.w, bias)
    elif grad:
        return _PackedLinear.apply(x, w.fwd, w.bwd, bias)
    return torch.ops.mkldnn._linear_pointwise(x, w.fwd, bias, "none", [], "")


def cast_weights(stack, dtype: torch.dtype, device: torch.device | None = None) -> list[dict]:
    """Per layer, the frozen tensors in `dtype` (norm weights stay float32); cast once, cached
    on the stack and refreshed when a weight's version counter changes (load_tensors). Where
    `prepack_available(device, dtype)`, the matrices are FrozenMatrix (use `lin`); in float32
    forward-only ones around the parameters themselves (no copy of the plain weight)."""
    device = device or stack.norm.weight.device
    packed = prepack_available(device, dtype)
    if dtype in (torch.float32, torch.float64) and not packed:   # float64: a parity check
        return [_layer_tensors(layer) for layer in stack.layers]
    cache = stack.__dict__.setdefault("_cast_cache", {})
    key = (dtype, packed, tuple((p.data_ptr(), p._version) for p in stack.parameters()))
    if cache.get("key") != key:
        layers = []
        for layer in stack.layers:
            t = _layer_tensors(layer)
            t = {k: (v if k.endswith("norm") or v is None else v.detach().to(dtype).contiguous())
                 for k, v in t.items()}
            if packed:
                t.update({k: FrozenMatrix(t[k], grad=dtype != torch.float32) for k in _MATRICES})
            layers.append(t)
        cache.clear()
        cache.update(key=key, layers=layers)
    return cache["layers"]


def _layer_tensors(layer) -> dict:
    a, m = layer.self_attn, layer.mlp
    return {"in_norm": layer.input_layernorm.weight, "post_norm": layer.post_attention_layernorm.weight,
            "q": a.q_proj.weight, "qb": a.q_proj.bias, "k": a.k_proj.weight, "kb": a.k_proj.bias,
            "v": a.v_proj.weight, "vb": a.v_proj.bias, "o": a.out_proj.weight, "ob": a.out_proj.bias,
            "gate": m.gate_proj.weight, "up": m.up_proj.weight, "down": m.down_proj.weight}


def _acc(dtype: torch.dtype) -> torch.dtype:
    """The accumulation and residual dtype of compute dtype `dtype`: float32 for bfloat16 and
    float32, float64 for float64 (parity check --precision float64)."""
    return torch.float64 if dtype == torch.float64 else torch.float32


def _rms(x: torch.Tensor, w: torch.Tensor, eps: float) -> torch.Tensor:
    x32 = x if x.dtype == torch.float64 else x.float()
    return w * (x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + eps))


def _attention(h, w, cfg, allowed, dtype):
    """Padded grid: h (B, S, H) normed, allowed (B, 1, 1, 1, S) key validity."""
    B, S, _ = h.shape
    Hq, Hkv, Dh = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
    r = Hq // Hkv
    hc = h.to(dtype)
    q = lin(hc, w["q"], w["qb"]).view(B, S, Hkv, r, Dh)                       # (B, S, Hkv, r, Dh)
    k = lin(hc, w["k"], w["kb"]).view(B, S, Hkv, Dh)
    v = lin(hc, w["v"], w["vb"]).view(B, S, Hkv, Dh)
    return lin(_scene_attention(q, k, v, allowed, dtype), w["o"], w["ob"])


def _scene_attention(q, k, v, allowed, dtype):
    """q (B, S, Hkv, r, Dh), k, v (B, S, Hkv, Dh), allowed (B, 1, 1, 1, S) -> (B, S, Hq*Dh)."""
    B, S, Hkv, r, Dh = q.shape
    s = torch.einsum("bqgrd,bkgd->bgrqk", q, k).to(_acc(dtype)) * Dh ** -0.5  # (B, Hkv, r, S, S)
    s = s.masked_fill(~allowed, float("-inf"))
    p = torch.softmax(s, dim=-1).nan_to_num(0.0).to(dtype)                  # empty rows -> 0
    return torch.einsum("bgrqk,bkgd->bqgrd", p, v).reshape(B, S, Hkv * r * Dh)


def _layer(x, w, cfg, allowed, dtype):
    x = x + _attention(_rms(x, w["in_norm"], cfg.rms_eps), w, cfg, allowed, dtype)
    return x + _mlp(x, w, cfg, dtype)


def _mlp(x, w, cfg, dtype):
    h = _rms(x, w["post_norm"], cfg.rms_eps).to(dtype)
    return lin(F.silu(lin(h, w["gate"])) * lin(h, w["up"]), w["down"])


def _packed_layer(h, w, cfg, kv_valid, rows, queries, dtype):
    """One layer on packed rows: h (T, H) float32 at the grid slots `rows` (Rows) of the
    (B, S) grid `kv_valid`. Projections and the MLP run on packed rows; attention runs per
    scene on the (B, S) grid (B * S^2 score pairs instead of T^2 for a (T, T) segment mask).
    queries: None (every row's output is wanted) or (picks (Tq,) rows of h, their Rows);
    keys are all T rows. Returns (Tq, H)."""
    B, S = kv_valid.shape
    Hq, Hkv, Dh = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
    picks, q_rows = (None, rows) if queries is None else queries
    hn = _rms(h, w["in_norm"], cfg.rms_eps).to(dtype)                         # (T, H)
    h_q = hn if picks is None else hn.index_select(0, picks)                 # (Tq, H)
    q = unpack(lin(h_q, w["q"], w["qb"]), q_rows.scatter, B, S).view(B, S, Hkv, Hq // Hkv, Dh)
    k = unpack(lin(hn, w["k"], w["kb"]), rows.scatter, B, S).view(B, S, Hkv, Dh)
    v = unpack(lin(hn, w["v"], w["vb"]), rows.scatter, B, S).view(B, S, Hkv, Dh)
    o = _scene_attention(q, k, v, kv_valid[:, None, None, None, :], dtype)    # (B, S, Hq*Dh)
    o = pack(o, q_rows.gather)                                                # (Tq, Hq*Dh)
    x = (h if picks is None else h.index_select(0, picks)) + lin(o, w["o"], w["ob"])
    return x + _mlp(x, w, cfg, dtype)


def fast_llm(stack, x: torch.Tensor, kv_valid: torch.Tensor | None = None, pack_tokens: bool = True,
             taps: dict | None = None, query_valid: torch.Tensor | None = None) -> torch.Tensor:
    """The LLMStack forward on x (B, S, H) float32, kv_valid (B, S) -> (B, S, H) float32.

    Equal to `stack(x, kv_valid)` on real tokens (float32: to rounding; bfloat16: as
    autocast). With pack_tokens the padded positions of the result are zero, and
    query_valid (B, S) bool (a subset of kv_valid) limits the outputs of the last layer to
    those tokens (every real token is still a key): the rows not wanted come out zero. The
    model asks for this when a sub-scene's memory is not needed (the last frame of a clip):
    then only the agent tokens are read.
    """
    cfg = stack.cfg
    dtype = torch.bfloat16 if cfg.compute_dtype == "bfloat16" else _acc(x.dtype)
    acc = _acc(dtype)
    B, S, _ = x.shape
    if kv_valid is None:
        kv_valid = torch.ones(B, S, dtype=torch.bool, device=x.device)
    weights = cast_weights(stack, dtype, x.device)
    with torch.autocast(x.device.type, enabled=False):
        if not pack_tokens:
            h = x.to(acc)
            allowed = kv_valid[:, None, None, None, :]                        # (B, 1, 1, 1, S)
            for j, w in enumerate(weights):
                h = _layer(h, w, cfg, allowed, dtype).to(acc)
                if taps is not None:
                    taps[f"llm.layers.{j}"] = h
            return _rms(h, stack.norm.weight, cfg.rms_eps)
        index, _ = pack_plan(kv_valid)
        rows = Rows(index, B * S, bucketed_rows(x.device))
        h = pack(x.to(acc), rows.gather)                                      # (T, H)
        out, queries = rows, None
        for j, w in enumerate(weights):
            if query_valid is not None and j == len(weights) - 1:
                picks = (query_valid & kv_valid).reshape(-1).index_select(0, index)
                picks = picks.nonzero().squeeze(1)                            # (Tq,)
                queries = rows.subset(picks)
                out = queries[1]
            h = _packed_layer(h, w, cfg, kv_valid, rows, queries, dtype).to(acc)
            if taps is not None:
                taps[f"llm.layers.{j}"] = unpack(h, out.scatter, B, S)
        return unpack(_rms(h, stack.norm.weight, cfg.rms_eps), out.scatter, B, S)
