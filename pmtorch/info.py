"""Parameter counts: `param_counts(model) -> {"trainable", "frozen", "modules"}`.

BatchNorm running statistics are buffers and are not counted.
"""

from __future__ import annotations

from torch import nn

__all__ = ["param_counts"]


def param_counts(model: nn.Module) -> dict:
    modules: dict[str, int] = {}
    trainable = frozen = 0
    for name, p in model.named_parameters():
        n = p.numel()
        top = name.split(".", 1)[0]
        modules[top] = modules.get(top, 0) + n
        if p.requires_grad:
            trainable += n
        else:
            frozen += n
    return {"trainable": trainable, "frozen": frozen, "modules": modules}
