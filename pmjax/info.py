"""Parameter counts (docs/ARCHITECTURE.md "Parameter counts"). BatchNorm stats not counted."""

from __future__ import annotations

import math

from flax import nnx

from pmjax.layers import Frozen, FrozenCopy

__all__ = ["param_counts"]


def param_counts(model: nnx.Module) -> dict:
    """{"trainable": int, "frozen": int, "modules": {top-level attribute: int}} (works on
    abstract models from nnx.eval_shape too)."""
    trainable = frozen = 0
    modules: dict[str, int] = {}
    for path, var in nnx.to_flat_state(nnx.state(model, nnx.Any(nnx.Param, Frozen))):
        if isinstance(var, FrozenCopy):   # a copy of a kernel counted already
            continue
        n = math.prod(var.get_value().shape)
        if isinstance(var, Frozen):
            frozen += n
        else:
            trainable += n
        top = str(path[0])
        modules[top] = modules.get(top, 0) + n
    return {"trainable": trainable, "frozen": frozen, "modules": modules}
