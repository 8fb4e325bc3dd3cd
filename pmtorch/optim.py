"""Optimiser (UPSTREAM_SPEC D.3): AdamW with two groups, clip by norm; the warmup-cosine
schedule per epoch is pmcore.trainspec.lr_at_epoch.

Decay: the weights of Linear and Conv1d layers. No decay: biases, LayerNorm / BatchNorm /
RMSNorm weights, the bare type-embedding parameters. Frozen parameters are in no group.
"""

from __future__ import annotations


import torch
from torch import nn

from pmcore.config import TrainConfig
from pmcore.trainspec import lr_at_epoch

__all__ = ["param_groups", "make_optimizer", "set_lr", "clip_gradients"]


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """[{"params", "names", "weight_decay": wd}, {..., "weight_decay": 0}] of trainable params."""
    decay_ids = set()
    for m in model.modules():
        if isinstance(m, (nn.Linear, nn.Conv1d)):
            decay_ids.add(id(m.weight))
    decay, no_decay = ([], []), ([], [])
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        grp = decay if id(p) in decay_ids else no_decay
        grp[0].append(p)
        grp[1].append(name)
    return [{"params": decay[0], "names": decay[1], "weight_decay": weight_decay},
            {"params": no_decay[0], "names": no_decay[1], "weight_decay": 0.0}]


def make_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    groups = [{k: v for k, v in g.items() if k != "names"}
              for g in param_groups(model, cfg.weight_decay)]
    # the multi-tensor kernels (torch picks them itself on CUDA; on CPU it must be asked)
    on_cpu = all(p.device.type == "cpu" for g in groups for p in g["params"])
    return torch.optim.AdamW(groups, lr=lr_at_epoch(cfg, 0), betas=tuple(cfg.betas),
                             eps=cfg.eps, foreach=True if on_cpu else None)


def set_lr(opt: torch.optim.Optimizer, lr: float) -> None:
    for g in opt.param_groups:
        g["lr"] = lr


def clip_gradients(params, max_norm: float) -> float:
    """Global L2-norm clip; returns the norm before clipping."""
    return float(torch.nn.utils.clip_grad_norm_([p for p in params if p.grad is not None],
                                                max_norm))
