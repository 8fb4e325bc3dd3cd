"""The frozen LLM block (PANGU_LAYER.md 2.6): Pangu / LLaMA decoder layers without RoPE and
without a causal mask, key-padding masked, followed by a unit-weight RMSNorm.

Shape letters: B batch, S tokens, H hidden size, I intermediate size.
Weights come in the pmcore.llm_weights file layout (`layers.{j}.self_attn.q_proj.weight`...),
which is exactly this module's state_dict without the final norm.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pmcore.config import LLMConfig
from pmcore.llm_weights import check_llm_tensors

from .layers import Attention

__all__ = ["RMSNorm", "SwiGLU", "DecoderLayer", "LLMStack"]


class RMSNorm(nn.Module):
    """weight * (x * rsqrt(mean(x^2) + eps)), statistics in float32 (float64 inputs: float64),
    cast back before weight."""

    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x):
        x32 = x if x.dtype == torch.float64 else x.float()
        xn = x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + self.eps)
        return self.weight * xn.to(x.dtype)


class SwiGLU(nn.Module):
    """down(silu(gate(x)) * up(x)), no biases: (B, S, H) -> (B, S, H)."""

    def __init__(self, hidden: int, intermediate: int):
        super().__init__()
        self.gate_proj = nn.Linear(hidden, intermediate, bias=False)
        self.up_proj = nn.Linear(hidden, intermediate, bias=False)
        self.down_proj = nn.Linear(intermediate, hidden, bias=False)

    def forward(self, x):
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class DecoderLayer(nn.Module):
    """h = x + attn(rms1 x); out = h + mlp(rms2 h). (B, S, H), kv_valid (B, S) -> (B, S, H)."""

    def __init__(self, cfg: LLMConfig):
        super().__init__()
        H = cfg.hidden_size
        self.input_layernorm = RMSNorm(H, cfg.rms_eps)
        self.self_attn = Attention(H, cfg.num_heads, cfg.num_kv_heads, bias=cfg.bias,
                                   head_dim=cfg.head_dim)
        self.post_attention_layernorm = RMSNorm(H, cfg.rms_eps)
        self.mlp = SwiGLU(H, cfg.intermediate_size)

    def forward(self, x, kv_valid=None, n_query=None):
        """n_query: only the first n_query tokens are computed as queries (all are keys);
        returns (B, n_query, H) then."""
        n = self.input_layernorm(x)
        if n_query is None:
            h = x + self.self_attn(n, kv_valid=kv_valid)
        else:
            h = x[:, :n_query] + self.self_attn(n[:, :n_query], n, kv_valid=kv_valid)
        return h + self.mlp(self.post_attention_layernorm(h))


class LLMStack(nn.Module):
    """layers[j] then the unit RMSNorm `norm` (weight fixed at ones). Frozen: requires_grad
    is False for every parameter, and `train()` keeps it in eval mode. Its fast drop-in, on
    packed real tokens (llm.pack_tokens), is pmtorch.fast.llm.fast_llm."""

    def __init__(self, cfg: LLMConfig):
        super().__init__()
        self.layers = nn.ModuleList(DecoderLayer(cfg) for _ in cfg.layers)
        self.norm = RMSNorm(cfg.hidden_size, cfg.rms_eps)
        self.cfg = cfg
        for p in self.parameters():
            p.requires_grad_(False)
        super().train(False)

    def train(self, mode: bool = True):
        return super().train(False)

    def forward(self, x, kv_valid=None, taps=None, n_query=None):
        """x (B, S, H), kv_valid (B, S) -> (B, S, H). n_query: only the outputs of the first
        n_query tokens are read (the agents, when the sub-scene's memory is not needed): the
        last layer computes those as queries, every token stays a key, rows >= n_query are 0."""
        S, last = x.shape[1], len(self.layers) - 1
        for j, layer in enumerate(self.layers):
            x = layer(x, kv_valid=kv_valid, n_query=n_query if j == last else None)
            if taps is not None:
                taps[f"llm.layers.{j}"] = x
        if n_query is not None:
            x = torch.cat([x, x.new_zeros(x.shape[0], S - n_query, x.shape[2])], 1)
        return self.norm(x)

    @torch.no_grad()
    def load_tensors(self, tensors: dict, where: str = "llm_tensors") -> None:
        """Copies weights in the pmcore.llm_weights layout (numpy or torch, float32); strict."""
        arrays = {k: (v.detach().cpu().numpy() if torch.is_tensor(v) else np.asarray(v))
                  for k, v in tensors.items()}
        check_llm_tensors(arrays, self.cfg, where)
        params = dict(self.named_parameters())
        for k, v in arrays.items():
            params[k].copy_(torch.from_numpy(np.ascontiguousarray(v)))
        self.norm.weight.fill_(1.0)
