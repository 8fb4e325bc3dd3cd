"""What this CPU offers the model's products: vendor, model, and the instruction sets that decide
how fast float32 and bfloat16 matrix products run.

Why it matters: the frozen LLM block is nearly all matrix products, so the machine's matmul
kernels set the speed. bfloat16 is fast only where the CPU computes it natively (AVX-512 BF16 or
AMX: Intel Cooper Lake / Sapphire Rapids and later, AMD Zen 4 and later); elsewhere torch
emulates it and XLA converts it, and the bfloat16 block runs slower than in float32. Measured on
an AMD EPYC Zen 3 with AVX2 only, the Pangu layer on one batch-1 frame (88
tokens): pmtorch 329 ms in bfloat16 against 53 ms in float32, pmjax 119 against 46 ms;
torch.mm in bfloat16 ran at 1.3 GFLOP/s against 170 in float32.
The upstream anchors of ../shared/data/upstream/ANCHORS.md were measured on a Sapphire-Rapids
class CPU (AVX-512 with bf16, AMX); ratios against them compare like with like only there.

`cpu_info()` reads /proc/cpuinfo (Linux); elsewhere the features are unknown (None), never
guessed. `bf16_note(info)` is the warning both twins give (pmtorch.device and pmjax.host
`emulated_bf16_warning`) when the LLM block is asked to compute in bfloat16 on a CPU without
native bfloat16.
"""

from __future__ import annotations

import os
import platform
import warnings
from pathlib import Path

__all__ = ["FEATURES", "cpu_info", "native_bf16", "anchor_class", "bf16_note", "warn_bf16",
           "describe"]

# /proc/cpuinfo flag names of the instruction sets that matter here.
FEATURES = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16")

_cache: dict = {}
_bf16_warned = False


def cpu_info(path: str | Path = "/proc/cpuinfo") -> dict:
    """{"model_name", "vendor", "logical_cpus", "usable_cpus", "features": {flag: bool | None},
    "native_bf16", "anchor_class"}; from `path` (the first processor's entry). Where the file
    is absent or has no flags line, every feature is None (unknown) and so are the two verdicts."""
    key = str(path)
    if key in _cache:
        return dict(_cache[key])
    fields: dict[str, str] = {}
    try:
        text = Path(path).read_text(errors="replace")
    except OSError:
        text = ""
    for line in text.splitlines():
        if not line.strip():
            if fields:
                break              # the first processor's entry is enough
            continue
        name, _, value = line.partition(":")
        fields.setdefault(name.strip(), value.strip())
    flags = fields.get("flags")
    have = set(flags.split()) if flags is not None else None
    features = {f: (None if have is None else f in have) for f in FEATURES}
    info = {
        "model_name": fields.get("model name") or platform.processor() or platform.machine(),
        "vendor": fields.get("vendor_id", ""),
        "logical_cpus": os.cpu_count(),
        "usable_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "features": features,
    }
    info["native_bf16"] = native_bf16(info)
    info["anchor_class"] = anchor_class(info)
    _cache[key] = info
    return dict(info)


def native_bf16(info: dict) -> bool | None:
    """True where the CPU computes bfloat16 products natively (AVX-512 BF16 or AMX-BF16)."""
    f = info["features"]
    if f["avx512_bf16"] is None:
        return None
    return bool(f["avx512_bf16"] or f["amx_bf16"])


def anchor_class(info: dict) -> bool | None:
    """True where the CPU has what the upstream anchors' CPU had: AVX-512 with AMX-BF16."""
    f = info["features"]
    if f["avx512f"] is None:
        return None
    return bool(f["avx512f"] and f["amx_bf16"])


def describe(info: dict) -> str:
    """One line: model, CPUs, the instruction sets present."""
    f = info["features"]
    if f["avx2"] is None:
        isa = "instruction sets unknown"
    else:
        isa = " ".join(k for k in FEATURES if f[k]) or "no AVX2"
    return f"{info['model_name']} ({info['usable_cpus'] or info['logical_cpus']} CPUs; {isa})"


def bf16_note(info: dict | None = None) -> str | None:
    """The warning for an LLM block computing in bfloat16 on this CPU, or None where bfloat16 is
    native (or the features are unknown: nothing is claimed then)."""
    info = info or cpu_info()
    if info["native_bf16"] is not False:
        return None
    return (f"llm.compute_dtype = 'bfloat16' on {describe(info)}: this CPU has neither AVX-512 "
            "BF16 nor AMX, so bfloat16 products are emulated (torch) or converted (XLA) and "
            "the frozen block runs slower than in float32, 2-6x at batch 1 on an AVX2-only "
            "CPU (set llm.compute_dtype = 'float32' here; bfloat16 pays on AMX CPUs, GPUs, "
            "TPUs and NPUs)")


def warn_bf16(info: dict | None = None, stacklevel: int = 2) -> str | None:
    """Issues `bf16_note` as a UserWarning (once per process for this machine's CPU; every time
    for a given `info`) and returns it, or None where there is nothing to say."""
    global _bf16_warned
    if info is None:
        if _bf16_warned:
            return None
        _bf16_warned = True
    note = bf16_note(info)
    if note:
        warnings.warn(note, stacklevel=stacklevel + 1)
    return note
