"""Upstream initialisation (UPSTREAM_SPEC B.9, C.4, C.5).

- Type embeddings: N(0, 0.02).
- Modules that exist when upstream's `initialize_weights` runs (hist_embed, pos_embed, blocks,
  norm, decoder, dense_predictor): every Linear xavier-uniform with zero bias. The lane
  encoder's point MLPs are Conv1d(k=1) upstream, so they keep the torch default, which for a
  Linear is the same distribution U(+-1/sqrt(fan_in)).
- A fused upstream projection (the agent encoder's qkv, and nn.MultiheadAttention's
  in_proj_weight when `attention_bias` is on, i.e. the original RealMotion) is xavier on the
  stacked (3C, C) matrix; we draw it stacked and split it into q/k/v. The fork's separate
  q/k/v/out projections (`attention_bias` off) are xavier one by one.
- Stream modules (scene_interact, traj_interact, traj_embed, stream_loc), the LLM mappers,
  convolutions and norms keep the torch defaults, except the attention projections (as above;
  nn.MultiheadAttention zeroes its biases, its out_proj weight keeps the Linear default) and
  the MLN gamma (weight 0, bias 1) / beta (0, 0).
"""

from __future__ import annotations

import torch
from torch import nn

from .layers import Attention

__all__ = ["init_weights"]


@torch.no_grad()
def _xavier_stacked(attn: Attention) -> None:
    q, k, v = attn.q_proj.weight, attn.k_proj.weight, attn.v_proj.weight
    w = torch.empty(q.shape[0] + k.shape[0] + v.shape[0], q.shape[1], device=q.device)
    nn.init.xavier_uniform_(w)
    a, b = q.shape[0], q.shape[0] + k.shape[0]
    q.copy_(w[:a]), k.copy_(w[a:b]), v.copy_(w[b:])


@torch.no_grad()
def _zero_biases(attn: Attention) -> None:
    for lin in (attn.q_proj, attn.k_proj, attn.v_proj, attn.out_proj):
        if lin.bias is not None:
            lin.bias.zero_()


@torch.no_grad()
def init_weights(model) -> None:
    cfg = model.cfg.model
    fused_mha = cfg.attention_bias
    nn.init.normal_(model.actor_type_embed, std=0.02)
    nn.init.normal_(model.lane_type_embed, std=0.02)
    for name in ("hist_embed", "pos_embed", "blocks", "norm", "decoder", "dense_predictor"):
        for m in getattr(model, name).modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    m.bias.zero_()
    for m in model.hist_embed.modules():
        if isinstance(m, Attention):
            _xavier_stacked(m)
    if fused_mha:
        for m in model.blocks.modules():
            if isinstance(m, Attention):
                _xavier_stacked(m)
    for name in ("scene_interact", "traj_interact"):
        mod = getattr(model, name, None)
        if mod is None:
            continue
        for m in mod.modules():
            if isinstance(m, Attention):
                if fused_mha:
                    _xavier_stacked(m)
                else:
                    for lin in (m.q_proj, m.k_proj, m.v_proj, m.out_proj):
                        nn.init.xavier_uniform_(lin.weight)
                _zero_biases(m)
        mod.mln.reset_film()
