"""pmtorch's fast paths: drop-ins for functions of the reference tree, chosen by config.

The reference tree (pmtorch/{model,llm,layers,...}.py) is the plain, upstream-shaped model:
every slot encoded, the frozen block on the padded (B, S) grid. With `model.fast` (the default)
`PanguMotion.forward` calls these instead, each with the same values, gradients and BatchNorm
statistics to float32 rounding (tests/test_fast_paths.py); `model.fast = false` runs the
reference alone (what `pmtorch export` traces). The seam is `PanguMotion.forward`, and each
path has its switch under `model.fast`:

| fast path | stands in for | switch |
| --- | --- | --- |
| `encoders.encode_agents` | `hist_embed(hist)` on every agent slot | `model.pack_encoders` |
| `encoders.encode_lanes` | `lane_embed(lanes, weight=)` on every lane slot | `model.pack_encoders` |
| `llm.fast_llm` | `LLMStack.forward` on the padded grid | `llm.pack_tokens` |
| `llm.linear` (inside fast_llm) | a frozen nn.Linear: oneDNN's pre-packed weight for float32 products of <= 128 rows without gradient on a CPU | `llm.pack_tokens` |
| bucketed row counts (`rows.Rows`) | the exact packed row counts | `model.pack_buckets` |

What each gains is in docs/PERFORMANCE.md.
"""

from .encoders import encode_agents, encode_lanes
from .llm import fast_llm
from .rows import Rows, bucketed, pack, pack_plan, unpack

__all__ = ["encode_agents", "encode_lanes", "fast_llm", "Rows", "bucketed",
           "pack", "pack_plan", "unpack"]
