"""pmtorch: the PyTorch twin of pmjax (docs/ARCHITECTURE.md).

Importing pmtorch must work on machines where the `torch_npu` package is installed but its
CANN runtime is missing. torch >= 2.5 auto-imports installed device backends (entry point
`torch.backends`) on `import torch`, and a broken torch_npu then makes `import torch` itself
fail. So before anything imports torch we switch that autoload off whenever torch_npu is
installed; `pmtorch.device` imports torch_npu itself, inside a guard, only when asked for.
"""

import importlib.util as _ilu
import os as _os

if "torch" not in __import__("sys").modules:
    try:
        _has_npu = _ilu.find_spec("torch_npu") is not None
    except (ImportError, ValueError):  # a broken package can fail even to be found
        _has_npu = True
    if _has_npu:
        _os.environ.setdefault("TORCH_DEVICE_BACKEND_AUTOLOAD", "0")
