"""Device selection: the only file that knows about Ascend NPU and CUDA.

`select_device("auto" | "npu" | "cuda" | "cpu") -> (torch.device, message)`; auto tries npu,
then cuda, then cpu and says which it took and why. `distributed_backend(device)` gives the
torch.distributed backend (hccl / nccl / gloo). `llm_autocast(device, dtype)` is the optional
bfloat16 autocast context for the frozen LLM block.
"""

from __future__ import annotations

import contextlib
import os

import torch

from pmbench.cpu import warn_bf16
from pmcore.errors import UserError

__all__ = ["DeviceError", "npu_status", "select_device", "distributed_backend", "llm_autocast",
           "device_for_rank", "emulated_bf16_warning", "cpu_threads", "set_cpu_threads",
           "synchronize"]

_NPU_FIX = ("install torch-npu matching torch 2.13 (`pip install 'pangumotion[npu]'`) and source "
            "the CANN toolkit (`source /usr/local/Ascend/ascend-toolkit/set_env.sh`), or pass "
            "--device cpu / --device cuda")

_npu_cache: tuple[bool, str] | None = None


def cpu_threads(requested: int = 0) -> tuple[int, str]:
    """(torch intra-op threads, why) for the CLI's train / eval / predict / stream.

    `requested` > 0 is taken as is, and so is OMP_NUM_THREADS when set. Otherwise every core
    of this process's CPU set when OpenMP waits passively (OMP_WAIT_POLICY=PASSIVE, which the
    CLI sets for these commands before torch is imported), else one core fewer, and 1 on a CPU
    set of 2 cores or fewer. With OpenMP's default active wait, threads spin at the end of
    every parallel region until the whole team arrives; when the batch loader's thread or
    another process takes a core, the team waits for its descheduled member and the spinning
    ones keep the core busy: on a shared 2-core machine that made the demo's train step 5-20x
    slower with 2 threads than with 1, while 2 passive threads were faster than 1
    (docs/PERFORMANCE.md, "pmtorch CPU threads").
    """
    if requested > 0:
        return requested, "--threads"
    if os.environ.get("OMP_NUM_THREADS"):
        return torch.get_num_threads(), "OMP_NUM_THREADS"
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    if os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE":
        return cores, f"{cores} core{'s' if cores != 1 else ''}, OMP_WAIT_POLICY=PASSIVE"
    if cores <= 2:
        return 1, (f"{cores} core{'s' if cores != 1 else ''} and OpenMP's active wait: more "
                   "threads would spin against the batch loader and other work")
    return cores - 1, f"{cores} cores and OpenMP's active wait: one left to the batch loader"


def set_cpu_threads(requested: int = 0) -> str:
    """Applies cpu_threads(requested); returns a one-line description."""
    n, why = cpu_threads(requested)
    if n != torch.get_num_threads():
        torch.set_num_threads(n)
    return f"{n} CPU thread{'s' if n != 1 else ''} ({why})"


class DeviceError(UserError, RuntimeError):
    """A requested device that this machine cannot provide."""


def npu_status() -> tuple[bool, str]:
    """(available, reason). Imports torch_npu lazily, inside a guard; the result is cached."""
    global _npu_cache
    if _npu_cache is not None:
        return _npu_cache
    try:
        import torch_npu  # noqa: F401  (registers torch.npu)
    except ImportError as e:
        _npu_cache = (False, f"torch_npu is not importable ({e})")
        return _npu_cache
    except Exception as e:  # a broken CANN install raises all sorts of errors on import
        _npu_cache = (False, f"torch_npu failed to import ({type(e).__name__}: {e})")
        return _npu_cache
    try:
        ok = bool(torch.npu.is_available()) and torch.npu.device_count() > 0
    except Exception as e:
        _npu_cache = (False, f"torch.npu.is_available() failed ({type(e).__name__}: {e})")
        return _npu_cache
    _npu_cache = (ok, "torch_npu loaded" if ok else "torch_npu loaded but no NPU is visible")
    return _npu_cache


def device_for_rank(kind: str, local_rank: int) -> torch.device:
    """The device of one process: `kind:local_rank` for accelerators, cpu otherwise."""
    if kind in ("npu", "cuda"):
        return torch.device(kind, local_rank)
    return torch.device("cpu")


def select_device(request: str = "auto", local_rank: int | None = None) -> tuple[torch.device, str]:
    """The torch.device for `request` and a one-line message saying what was chosen and why.

    Raises DeviceError (naming the fix) when an explicitly requested device is absent.
    """
    if local_rank is None:
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    request = request.lower()
    if request not in ("auto", "npu", "cuda", "cpu"):
        raise DeviceError(f"--device {request!r}: expected auto, npu, cuda or cpu")
    if request == "cpu":
        return torch.device("cpu"), "device: cpu (requested)"
    if request == "npu":
        ok, why = npu_status()
        if not ok:
            raise DeviceError(f"--device npu: no usable Ascend NPU: {why}. Fix: {_NPU_FIX}")
        torch.npu.set_device(local_rank)
        return torch.device("npu", local_rank), f"device: npu:{local_rank} (requested; {why})"
    if request == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError("--device cuda: torch.cuda.is_available() is False (CPU-only torch "
                              "build or no visible GPU); pass --device cpu or --device npu")
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank), f"device: cuda:{local_rank} (requested)"
    ok, why = npu_status()
    if ok:
        torch.npu.set_device(local_rank)
        return torch.device("npu", local_rank), f"device: npu:{local_rank} (auto; {why})"
    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank)
        return (torch.device("cuda", local_rank),
                f"device: cuda:{local_rank} (auto; no NPU: {why})")
    return torch.device("cpu"), f"device: cpu (auto; no NPU: {why}; no CUDA)"


def synchronize(device) -> None:
    """Waits for the work queued on `device` (CUDA, Ascend NPU); nothing on the CPU."""
    kind = torch.device(device).type
    if kind == "cuda":
        torch.cuda.synchronize(device)
    elif kind == "npu":
        torch.npu.synchronize(device)


def distributed_backend(device: torch.device | str) -> str:
    """hccl on NPU, nccl on CUDA, gloo on CPU."""
    kind = torch.device(device).type
    return {"npu": "hccl", "cuda": "nccl"}.get(kind, "gloo")


def emulated_bf16_warning(device: torch.device | str, info: dict | None = None) -> str | None:
    """pmbench.cpu.warn_bf16 (once per process unless `info` is given) where the frozen block is
    to compute in bfloat16 on a CPU: without native bfloat16 torch emulates the products
    (F.linear ~20 GFLOP/s, torch.mm ~1 GFLOP/s on an AVX2-only AMD EPYC, against ~170 in
    float32). Returns the message, or None where there is nothing to say."""
    if torch.device(device).type != "cpu":
        return None
    return warn_bf16(info, stacklevel=3)   # the caller of llm_autocast


def llm_autocast(device: torch.device | str, dtype: str = "float32"):
    """The context the frozen LLM block runs in: a no-op for float32, bf16 autocast otherwise
    (with `emulated_bf16_warning` on a CPU that lacks native bfloat16)."""
    if dtype == "float32":
        return contextlib.nullcontext()
    if dtype != "bfloat16":
        raise ValueError(f"llm.compute_dtype must be float32 or bfloat16, got {dtype!r}")
    emulated_bf16_warning(device)
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
