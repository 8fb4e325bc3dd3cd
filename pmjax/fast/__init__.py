"""pmjax's fast implementations: drop-ins for reference modules of the plain tree (pmjax/*.py),
each with the same leaves and the same values to float32 rounding (tests/test_fast_paths.py).

`install(model, cfg)` swaps them in: the class of a module instance, and for the packed block
the transposed kernel copies (FrozenCopy: in no checkpoint, conversion or parameter count;
`refresh` recomputes them whenever the kernels are assigned). The rest of the state, and so
checkpoints and parity.naming, stay the reference tree's. PanguMotion calls it when built with
model.fast (the default); model.fast = false runs the reference tree alone.

Each is kept for a measured speed-up (AMD EPYC Zen 3, 2 vCPU; docs/PERFORMANCE.md items):
- "llm" (pmjax.fast.llm, with llm.pack_tokens): the frozen block on the packed real tokens
  (llm.pack_tokens' doc: 1.4x the train step on batches with much padding), its frozen
  linears on transposed kernel copies (PanguMotion stream step -10 %, item 21).
- "lane_channel_major" (pmjax.fast.lane_encoder): train step -12 % RealMotion, -10 %
  PanguMotion (item 22); the encoder's forward + backward at the demo batch 1.06x.
- "rows_linear" (pmjax.fast.layers): train step -8 % RealMotion (item 23); forward + backward
  at the demo batch 1.16x for an encoder block, 1.23x for the agent encoder.
- "im2col_conv" (pmjax.fast.layers): RealMotion train step 2.94 -> 2.58 s (item 10; the agent
  encoder of RealMotion and PanguMotion alike); at the demo's narrow encoder its forward +
  backward is 1.06x.
Not kept: the packed block's own VJP (a hand-written backward over a second switch): the train
step within noise of autodiff, its gain was memory (item 13); the fast forward on the padded
grid (the reference LLMStack is that).
"""

from __future__ import annotations

from flax import nnx

__all__ = ["PATHS", "KEPT", "install", "refresh"]

PATHS = ("rows_linear", "im2col_conv", "lane_channel_major", "llm")
KEPT = PATHS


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
    from .llm import PackedLLMStack, TransposedLinear

    from pmjax.stream import MLN

    swaps = _swaps(cfg, paths)
    # MLN's gamma and beta read one row per scene, (B, 1, D): nothing for rows to gain
    keep = {id(lin) for _, m in nnx.iter_modules(model) if isinstance(m, MLN)
            for lin in (m.gamma, m.beta)}
    for _, sub in nnx.iter_modules(model):
        new = swaps.get(type(sub))
        if new is not None and id(sub) not in keep:
            sub.__class__ = new
    for _, sub in nnx.iter_modules(model):
        if isinstance(sub, PackedLLMStack):           # its frozen linears read kernel_t
            for _, lin in nnx.iter_modules(sub):
                if isinstance(lin, nnx.Linear):
                    lin.__class__ = TransposedLinear
    refresh(model)
    return model


def refresh(module: nnx.Module) -> int:
    """Recomputes the arrays the fast paths derive from the weights under `module` (the
    TransposedLinears' kernel_t) after the weights were assigned; returns how many."""
    from .llm import TransposedLinear

    n = 0
    for _, sub in nnx.iter_modules(module):
        if isinstance(sub, TransposedLinear):
            sub.refresh()
            n += 1
    return n
