"""Shared building blocks (docs/ARCHITECTURE.md "Shared building blocks").

Shape letters: B batch (or any leading rows), Sq query tokens, Sk key tokens, C channels.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["dropout", "keep_mask", "drop_path", "Mlp", "Attention", "Block", "BatchNorm", "set_sync_batchnorm"]


_KEEP_BITS = 15  # dropout resolution on CPU: p is rounded to a multiple of 2^-15


def _random_words(n: int) -> torch.Tensor:
    """n random int64 words: numpy's SFC64 generator seeded by one draw of torch's default
    generator (so masks follow torch.manual_seed). SFC64 fills ~3x faster than torch's CPU
    `random_()` (mt19937), whose single-threaded fill was ~4 % of a PanguMotion train step."""
    seed = int(torch.empty((), dtype=torch.int64).random_())
    return torch.from_numpy(np.random.SFC64(seed).random_raw(n).view(np.int64))


def keep_mask(shape, p: float) -> torch.Tensor:
    """Bool mask of `shape`, each entry False with probability p (independently), on CPU from
    raw generator bits: one 64-bit word gives four 16-bit lanes, of which the low 15 bits are
    compared with round(p * 2^15). Measured about 4x cheaper than `bernoulli_` (one generator
    call per entry); bernoulli_ masks were a third of a RealMotion train step on CPU
    (`dropout` uses F.dropout on CUDA / NPU). Reproducible under torch.manual_seed like
    F.dropout (not the same masks)."""
    n = 1
    for d in shape:
        n *= int(d)
    if n == 0:
        return torch.ones(shape, dtype=torch.bool)
    bits = _random_words((n + 3) // 4).view(torch.int16)[:n]
    threshold = round(p * (1 << _KEEP_BITS))
    return (bits.view(shape) & ((1 << _KEEP_BITS) - 1)) >= threshold


def dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """Inverted dropout (F.dropout semantics: zero with probability p, scale 1/(1-p)) with the
    cheap `keep_mask` on CPU; identity unless training and p > 0."""
    if not training or p == 0.0:
        return x
    if x.device.type != "cpu":
        return F.dropout(x, p, True)
    if p >= 1.0:
        return x * 0.0
    scale = keep_mask(x.shape, p).to(x.dtype).mul_(1.0 / (1.0 - p))  # no grad: a constant
    return x * scale


def drop_path(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """Per-sample stochastic depth over axis 0, scaled by 1/keep (identity unless training)."""
    if p == 0.0 or not training:
        return x
    keep = 1.0 - p
    mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
    return x * mask / keep


class Mlp(nn.Module):
    """fc1 -> act -> dropout -> fc2 -> dropout (one dropout used twice); exact (erf) GELU."""

    def __init__(self, in_features: int, hidden: int, out_features: int | None = None,
                 act: str = "gelu", drop: float = 0.0):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden)
        self.fc2 = nn.Linear(hidden, out_features or in_features)
        if act not in ("gelu", "relu"):
            raise ValueError(f"Mlp act must be gelu or relu, got {act!r}")
        self.act = act
        self.drop = drop

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.fc1(x)
        x = F.gelu(x) if self.act == "gelu" else F.relu(x)
        x = dropout(x, self.drop, self.training)
        x = self.fc2(x)
        return dropout(x, self.drop, self.training)


class Attention(nn.Module):
    """Multi-head (grouped-query) attention with separate q/k/v/out projections.

    `attn(x (B, Sq, C), kv (B, Sk, C) = x, kv_valid (B, Sk) bool, mask (Sq, Sk) | (B, Sq, Sk)
    bool) -> (B, Sq, C)`. True in kv_valid / mask means "may attend". Scores are scaled by
    head_dim^-0.5, masked with -inf, soft-maxed in float32; a query row with no allowed key
    gets zero attention output (then out_proj). KV head g serves query heads g*r .. g*r+r-1.
    """

    def __init__(self, dim: int, num_heads: int, num_kv_heads: int | None = None,
                 bias: bool = True, head_dim: int | None = None, attn_drop: float = 0.0,
                 proj_drop: float = 0.0):
        super().__init__()
        self.num_heads = num_heads
        self.num_kv_heads = num_kv_heads or num_heads
        if num_heads % self.num_kv_heads:
            raise ValueError(f"num_heads {num_heads} not a multiple of {self.num_kv_heads}")
        self.head_dim = head_dim or dim // num_heads
        self.scale = self.head_dim ** -0.5
        self.q_proj = nn.Linear(dim, num_heads * self.head_dim, bias=bias)
        self.k_proj = nn.Linear(dim, self.num_kv_heads * self.head_dim, bias=bias)
        self.v_proj = nn.Linear(dim, self.num_kv_heads * self.head_dim, bias=bias)
        self.out_proj = nn.Linear(num_heads * self.head_dim, dim, bias=bias)
        self.attn_drop = attn_drop
        self.proj_drop = proj_drop

    def forward(self, x, kv=None, kv_valid=None, mask=None):
        kv = x if kv is None else kv
        out = self.attend(self.q_proj(x), self.k_proj(kv), self.v_proj(kv), kv_valid, mask)
        return dropout(self.out_proj(out), self.proj_drop, self.training)

    def attend(self, q, k, v, kv_valid=None, mask=None):
        """The attention between projections: q (B, Sq, Hq*Dh), k, v (B, Sk, Hkv*Dh) ->
        (B, Sq, Hq*Dh), the input of out_proj. kv_valid, mask as in forward."""
        b, sq, _ = q.shape
        sk = k.shape[1]
        hq, hkv, dh = self.num_heads, self.num_kv_heads, self.head_dim
        r = hq // hkv
        # GQA without repeating K/V: the r query heads of KV head g are stacked along the
        # query axis, (B, Hkv, r*Sq, Dh), which is (B, Hq, Sq, .) in memory (head g*r + j).
        q = q.view(b, sq, hkv, r, dh).permute(0, 2, 3, 1, 4)       # (B, Hkv, r, Sq, Dh)
        q = q.reshape(b, hkv, r * sq, dh) * self.scale              # scaled before the scores
        k = k.view(b, sk, hkv, dh).transpose(1, 2)                  # (B, Hkv, Sk, Dh)
        v = v.view(b, sk, hkv, dh).transpose(1, 2)
        scores = torch.matmul(q, k.transpose(-1, -2)).view(b, hq, sq, sk)  # (B, Hq, Sq, Sk)
        allowed = None
        if kv_valid is not None:
            allowed = kv_valid[:, None, None, :]                    # (B, 1, 1, Sk)
        if mask is not None:
            m = mask[None, None] if mask.ndim == 2 else mask[:, None]  # (B|1, 1, Sq, Sk)
            allowed = m if allowed is None else allowed & m
        any_key = None
        if allowed is not None:
            # one additive bias (B|1, 1, Sq|1, Sk) instead of two masked fills of the scores:
            # -inf where not allowed, 0 in rows that allow no key (then zeroed below)
            any_key = allowed.any(-1, keepdim=True)                 # (B|1, 1, Sq|1, 1)
            bias = torch.zeros(allowed.shape, dtype=scores.dtype, device=scores.device)
            bias = bias.masked_fill_(~allowed & any_key, float("-inf"))
            scores = scores + bias
        acc = scores if scores.dtype == torch.float64 else scores.float()
        probs = torch.softmax(acc, dim=-1).to(q.dtype)              # float32 (or wider)
        if any_key is not None:
            probs = probs * any_key.to(probs.dtype)
        probs = dropout(probs, self.attn_drop, self.training)
        out = torch.matmul(probs.view(b, hkv, r * sq, sk), v)        # (B, Hkv, r*Sq, Dh)
        return out.view(b, hkv, r, sq, dh).permute(0, 3, 1, 2, 4).reshape(b, sq, hq * dh)


class Block(nn.Module):
    """Pre-norm transformer block: x + dp(attn(norm1 x)), then x + dp(mlp(norm2 x))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, bias: bool = True,
                 drop: float = 0.0, attn_drop: float = 0.0, drop_path: float = 0.0,
                 ln_eps: float = 1e-5, proj_drop: float = 0.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=ln_eps)
        self.attn = Attention(dim, num_heads, bias=bias, attn_drop=attn_drop, proj_drop=proj_drop)
        self.norm2 = nn.LayerNorm(dim, eps=ln_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim, drop=drop)
        self.drop_path = drop_path

    def forward(self, x, kv_valid=None, mask=None):
        x = x + drop_path(self.attn(self.norm1(x), kv_valid=kv_valid, mask=mask),
                          self.drop_path, self.training)
        return x + drop_path(self.mlp(self.norm2(x)), self.drop_path, self.training)


class BatchNorm(nn.BatchNorm1d):
    """torch BatchNorm1d over (n, C) rows, optionally synchronised across processes.

    With `sync = True` and torch.distributed initialised, training statistics are global: the
    mean and the (biased, two-pass) variance over every process's rows, through autograd-aware
    all-reduces, so that it runs on any backend (gloo included, unlike nn.SyncBatchNorm).
    running_var is updated with the unbiased global variance, as torch does.
    """

    sync: bool = False
    sync_group = None  # a process group of its own, apart from DDP's gradient all-reduces

    def forward(self, x: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
        """x (n, C). weight (n,), training only: row i stands for weight[i] identical rows in
        the statistics (0 leaves it out; the lane encoder passes the rows
        pmcore.masks.lane_bn_mask counts); the same mean and variance as the rows repeated."""
        import torch.distributed as dist

        sync = self.sync and self.training and dist.is_available() and dist.is_initialized()
        if not self.training or (weight is None and not sync):
            return super().forward(x)
        if sync:
            import warnings

            from torch.distributed.nn.functional import all_reduce as _all_reduce

            def reduce(t):  # autograd-aware; its deprecation notice would flood logs
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", FutureWarning)
                    return _all_reduce(t, group=self.sync_group or dist.group.WORLD)
        else:
            def reduce(t):
                return t
        if weight is None:
            n = torch.full((1,), float(x.shape[0]), device=x.device, dtype=x.dtype)
            s = x.sum(0)
        else:
            w = weight.to(x.dtype)
            n, s = w.sum(0, keepdim=True), w @ x                              # GEMV: one pass
        stats = reduce(torch.cat([s, n]))                                    # (C + 1,)
        count = stats[-1].detach()
        safe = count.clamp_min(1)                                            # no counted row: 0, not NaN
        mean = stats[:-1] / safe                                             # (C,)
        d = x - mean
        d2 = (d * d).sum(0) if weight is None else w @ (d * d)
        var = reduce(d2) / safe                                              # biased, (C,)
        with torch.no_grad():
            m = self.momentum
            self.running_mean.mul_(1 - m).add_(m * mean.detach())
            self.running_var.mul_(1 - m).add_(m * var.detach() * count / (count - 1).clamp_min(1))
            self.num_batches_tracked.add_(1)
        return torch.addcmul(self.bias, d, self.weight * torch.rsqrt(var + self.eps))


def set_sync_batchnorm(model: nn.Module, sync: bool = True, group=None) -> int:
    """Switches every BatchNorm of `model` to synchronised statistics over `group` (default:
    the world); returns how many."""
    n = 0
    for m in model.modules():
        if isinstance(m, BatchNorm):
            m.sync = sync
            m.sync_group = group
            n += 1
    return n
