"""Lazy tensor readers over source checkpoints (safetensors, sharded or not; torch .bin/.pth).

A reader maps a source key to (file, shape, dtype) from the file headers, reads one tensor on
demand as float32 numpy (bf16/fp16 -> fp32 is exact), and records which files it read.
Torch files are opened with `torch.load(weights_only=True, mmap=True)` only: no pickle code runs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pmcore.errors import UserError

__all__ = ["SourceError", "SafetensorsReader", "TorchReader", "open_hf_dir"]


class SourceError(UserError, ValueError):
    """A source checkpoint that cannot be read as asked (missing file, key, bad index)."""


class SafetensorsReader:
    """Keys of one `.safetensors` file, or of the shards named by an index's `weight_map`."""

    def __init__(self, files: dict[str, Path], where: str):
        from safetensors import safe_open

        self.where = where
        self._file_of: dict[str, Path] = {}
        self._header: dict[str, tuple[tuple[int, ...], str]] = {}
        self.files_read: set[Path] = set()
        for key, path in files.items():
            if not path.is_file():
                raise SourceError(f"{where}: {key} is mapped to {path.name}, which does not exist")
        for path in sorted(set(files.values())):
            try:
                with safe_open(str(path), framework="pt") as f:
                    for k in f.keys():
                        sl = f.get_slice(k)
                        if files.get(k, path) == path:
                            self._file_of[k] = path
                            self._header[k] = (tuple(sl.get_shape()), sl.get_dtype())
            except Exception as e:  # safetensors raises its own error types
                raise SourceError(f"{path}: not a readable safetensors file, truncated or "
                                  f"damaged ({type(e).__name__}: {e}); download it again"
                                  ) from None
        named = {k for k in files if k != "*"}
        absent = sorted(k for k in named if k not in self._header)
        if absent:
            raise SourceError(f"{where}: the index maps {absent[:5]} to shards that lack them")

    @classmethod
    def single(cls, path: Path) -> "SafetensorsReader":
        if not path.is_file():
            raise SourceError(f"{path} does not exist")
        return cls({"*": path}, str(path))

    @classmethod
    def indexed(cls, index: Path) -> "SafetensorsReader":
        try:
            wm = json.loads(index.read_text())["weight_map"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise SourceError(f"{index}: not an index with a weight_map ({e})") from None
        return cls({k: index.parent / v for k, v in wm.items()}, str(index))

    def __contains__(self, key: str) -> bool:
        return key in self._header

    def shape(self, key: str) -> tuple[int, ...]:
        return self._header[key][0]

    def dtype(self, key: str) -> str:
        return self._header[key][1]

    def read(self, key: str) -> np.ndarray:
        from safetensors import safe_open

        path = self._file_of[key]
        self.files_read.add(path)
        try:
            with safe_open(str(path), framework="pt") as f:
                return f.get_tensor(key).float().numpy()
        except Exception as e:  # safetensors raises its own error types
            raise SourceError(f"{path}: cannot read tensor {key}, the file is truncated or "
                              f"damaged ({type(e).__name__}: {e}); download it again") from None


class TorchReader:
    """Keys of torch state-dict files (`pytorch_model*.bin`, Meta `consolidated.*.pth`)."""

    def __init__(self, files: list[Path], where: str):
        import torch

        self.where = where
        self._tensors: dict = {}
        self._file_of: dict[str, Path] = {}
        self.files_read: set[Path] = set()
        for path in files:
            try:
                try:
                    sd = torch.load(str(path), map_location="cpu", weights_only=True, mmap=True)
                except RuntimeError:  # legacy (non-zip) format cannot be memory-mapped
                    sd = torch.load(str(path), map_location="cpu", weights_only=True)
            except Exception as e:  # noqa: BLE001 - a truncated or foreign file
                raise SourceError(f"{path}: not a readable torch state dict, truncated or "
                                  f"damaged ({type(e).__name__}: {str(e).splitlines()[0]})"
                                  ) from None
            if not isinstance(sd, dict):
                raise SourceError(f"{path}: expected a state dict, got {type(sd).__name__}")
            for k, v in sd.items():
                if k in self._tensors:
                    raise SourceError(f"{where}: {k} appears in {self._file_of[k].name} and {path.name}")
                if isinstance(v, torch.Tensor):
                    self._tensors[k], self._file_of[k] = v, path

    def __contains__(self, key: str) -> bool:
        return key in self._tensors

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(self._tensors[key].shape)

    def dtype(self, key: str) -> str:
        return str(self._tensors[key].dtype).removeprefix("torch.")

    def read(self, key: str) -> np.ndarray:
        self.files_read.add(self._file_of[key])
        return self._tensors[key].float().numpy().copy()


def open_hf_dir(d: Path):
    """The reader for an HF model directory: safetensors index, model.safetensors, .bin index,
    or pytorch_model.bin, in that order."""
    if (d / "model.safetensors.index.json").is_file():
        return SafetensorsReader.indexed(d / "model.safetensors.index.json")
    if (d / "model.safetensors").is_file():
        return SafetensorsReader.single(d / "model.safetensors")
    if (d / "pytorch_model.bin.index.json").is_file():
        idx = d / "pytorch_model.bin.index.json"
        try:
            names = sorted(set(json.loads(idx.read_text())["weight_map"].values()))
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise SourceError(f"{idx}: not an index with a weight_map ({e})") from None
        return TorchReader([d / n for n in names], str(idx))
    if (d / "pytorch_model.bin").is_file():
        return TorchReader([d / "pytorch_model.bin"], str(d))
    raise SourceError(f"{d}: no model.safetensors(.index.json) or pytorch_model.bin(.index.json)")
