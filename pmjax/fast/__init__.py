"""pmjax's fast implementations: drop-ins for reference modules of the plain tree (pmjax/*.py),
each with the same leaves and the same values to float32 rounding (tests/test_fast_paths.py).

`install(model, cfg)` swaps them in (the class of a module instance, nothing else: the state,
and so checkpoints and parity.naming, stay the reference's). PanguMotion calls it when built
with model.fast (the default); model.fast = false runs the reference tree alone.

Kept, each measured faster on a figure `pmjax bench` prints (docs/PERFORMANCE.md):
- "llm": the frozen block on packed real tokens (pmjax.fast.llm), with llm.pack_tokens.
"""

from __future__ import annotations

from flax import nnx

__all__ = ["PATHS", "KEPT", "install"]

PATHS = ("rows_linear", "im2col_conv", "lane_channel_major", "llm")
KEPT = ("rows_linear", "im2col_conv", "lane_channel_major", "llm")


def _swaps(cfg, paths):
    from pmjax.lane_encoder import LaneEncoder
    from pmjax.layers import Conv1d
    from pmjax.llm import LLMStack

    from .lane_encoder import ChannelMajorLaneEncoder
    from .layers import Im2colConv1d, RowsLinear
    from .llm import PackedLLMStack

    out = {}
    if "rows_linear" in paths:
        out[nnx.Linear] = RowsLinear
    if "im2col_conv" in paths:
        out[Conv1d] = Im2colConv1d
    if "lane_channel_major" in paths:
        out[LaneEncoder] = ChannelMajorLaneEncoder
    if "llm" in paths and cfg.llm.pack_tokens:
        out[LLMStack] = PackedLLMStack
    return out


def install(model: nnx.Module, cfg, paths=KEPT) -> nnx.Module:
    """Swaps the fast implementations `paths` (default: the kept ones) into `model` in place;
    returns it."""
    swaps = _swaps(cfg, paths)
    for _, sub in nnx.iter_modules(model):
        new = swaps.get(type(sub))
        if new is not None:
            sub.__class__ = new
    return model
