"""The framework-neutral weights file of the frozen LLM block.

One safetensors file, float32 tensors in the PyTorch layout (Linear weight (out, in)), with our
layer names; `j` is the position in `llm.layers` (0-based), not the source layer index:

    layers.{j}.input_layernorm.weight            (H,)
    layers.{j}.self_attn.q_proj.weight           (Hq*Dh, H)      .bias (Hq*Dh,)  if bias
    layers.{j}.self_attn.k_proj.weight           (Hkv*Dh, H)     .bias (Hkv*Dh,) if bias
    layers.{j}.self_attn.v_proj.weight           (Hkv*Dh, H)     .bias (Hkv*Dh,) if bias
    layers.{j}.self_attn.out_proj.weight         (H, Hq*Dh)      .bias (H,)      if bias
    layers.{j}.post_attention_layernorm.weight   (H,)
    layers.{j}.mlp.gate_proj.weight              (I, H)
    layers.{j}.mlp.up_proj.weight                (I, H)
    layers.{j}.mlp.down_proj.weight              (H, I)

The final RMSNorm of the block is not stored: its weight is fixed at one (PANGU_LAYER.md 2.6).

Metadata (safetensors `__metadata__`, all strings):
    format            "pangumotion-llm-v1"
    kind              "pangu" | "llama" | "random"
    source_layers     JSON list of the source layer indices, e.g. "[25]"
    source_config     JSON of the source model config (config.json / params.json)
    source_sha256     JSON {file name: sha256} of the source checkpoint files read
    shape             JSON {hidden_size, intermediate_size, num_heads, num_kv_heads, head_dim,
                      bias, rms_eps}

Both twins load this file through `load_llm_weights`, which checks every key, shape and dtype
against the config. Training checkpoints store `file_sha256(path)` instead of the tensors.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np

from pmcore.config import LLMConfig
from pmcore.errors import UserError, first_nonfinite

__all__ = [
    "FORMAT", "LLMWeightsError", "expected_llm_shapes", "save_llm_weights", "load_llm_weights",
    "read_llm_metadata", "random_llm_weights", "file_sha256", "resolve_llm_weights",
]

FORMAT = "pangumotion-llm-v1"


class LLMWeightsError(UserError, ValueError):
    """A weights file that does not match the config or the format."""


def expected_llm_shapes(cfg: LLMConfig) -> dict[str, tuple[int, ...]]:
    """Key -> shape of every tensor the weights file must hold for this config."""
    H, I = cfg.hidden_size, cfg.intermediate_size
    q, kv = cfg.num_heads * cfg.head_dim, cfg.num_kv_heads * cfg.head_dim
    out: dict[str, tuple[int, ...]] = {}
    for j in range(len(cfg.layers)):
        p = f"layers.{j}."
        out[p + "input_layernorm.weight"] = (H,)
        for name, rows in (("q_proj", q), ("k_proj", kv), ("v_proj", kv)):
            out[p + f"self_attn.{name}.weight"] = (rows, H)
            if cfg.bias:
                out[p + f"self_attn.{name}.bias"] = (rows,)
        out[p + "self_attn.out_proj.weight"] = (H, q)
        if cfg.bias:
            out[p + "self_attn.out_proj.bias"] = (H,)
        out[p + "post_attention_layernorm.weight"] = (H,)
        out[p + "mlp.gate_proj.weight"] = (I, H)
        out[p + "mlp.up_proj.weight"] = (I, H)
        out[p + "mlp.down_proj.weight"] = (H, I)
    return out


def _shape_meta(cfg: LLMConfig) -> dict:
    return {"hidden_size": cfg.hidden_size, "intermediate_size": cfg.intermediate_size,
            "num_heads": cfg.num_heads, "num_kv_heads": cfg.num_kv_heads,
            "head_dim": cfg.head_dim, "bias": cfg.bias, "rms_eps": cfg.rms_eps}


def check_llm_tensors(tensors: dict[str, np.ndarray], cfg: LLMConfig, where: str) -> None:
    want = expected_llm_shapes(cfg)
    missing = sorted(set(want) - set(tensors))
    extra = sorted(set(tensors) - set(want))
    if missing or extra:
        raise LLMWeightsError(f"{where}: missing tensors {missing}; unexpected tensors {extra}")
    for k, shape in want.items():
        t = tensors[k]
        if tuple(t.shape) != shape:
            raise LLMWeightsError(f"{where}: {k} has shape {tuple(t.shape)}, expected {shape}")
        if t.dtype != np.float32:
            raise LLMWeightsError(f"{where}: {k} has dtype {t.dtype}, expected float32")
    bad = first_nonfinite((k, tensors[k]) for k in want)
    if bad is not None:
        raise LLMWeightsError(f"{where}: tensor {bad[0]} is not finite ({bad[1]}): the file "
                              "is damaged or was converted from a broken checkpoint; "
                              "convert it again")


def save_llm_weights(path: str | Path, tensors: dict[str, np.ndarray], cfg: LLMConfig, *,
                     kind: str, source_layers, source_config: dict | None = None,
                     source_sha256: dict | None = None) -> Path:
    """Writes a weights file after checking it against `cfg`; returns the path."""
    from safetensors.numpy import save_file

    path = Path(path)
    tensors = {k: np.ascontiguousarray(v) for k, v in tensors.items()}
    check_llm_tensors(tensors, cfg, str(path))
    meta = {
        "format": FORMAT,
        "kind": kind,
        "source_layers": json.dumps([int(i) for i in source_layers]),
        "source_config": json.dumps(source_config or {}, sort_keys=True),
        "source_sha256": json.dumps(source_sha256 or {}, sort_keys=True),
        "shape": json.dumps(_shape_meta(cfg), sort_keys=True),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    save_file(tensors, str(tmp), metadata=meta)
    tmp.replace(path)
    return path


_CONVERT = "make one with `parity convert pangu --hf DIR --layers L --out FILE`"


def _sniff(path: Path) -> str:
    """What a file that safetensors cannot open looks like, from its first bytes."""
    with open(path, "rb") as f:
        head = f.read(9)
    if head[8:9] == b"{" and int.from_bytes(head[:8], "little") < 1 << 30:
        return "a safetensors header, but the file is truncated or damaged: convert it again"
    if head[:1] == b"\x80":
        return "a Python pickle (e.g. a torch .bin/.pt file)"
    if head[:2] == b"PK":
        return "a zip archive (e.g. a torch .pt/.bin file)"
    if len(head) < 8:
        return f"{path.stat().st_size} bytes long"
    return "not in the safetensors layout, or truncated"


def read_llm_metadata(path: str | Path) -> dict:
    from safetensors import safe_open

    path = Path(path)
    if path.is_dir():
        raise LLMWeightsError(f"llm.weights {path} is a directory: pass the converted "
                              f".safetensors file ({_CONVERT})")
    if not path.is_file():
        raise LLMWeightsError(f"LLM weights file {path} does not exist ({_CONVERT})")
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = dict(f.metadata() or {})
    except Exception as e:  # safetensors raises its own error types
        raise LLMWeightsError(f"{path}: not a safetensors file ({_sniff(path)}; safetensors "
                              f"says: {e}); llm.weights takes a converted weights file "
                              f"({_CONVERT})") from None
    if meta.get("format") != FORMAT:
        if "format" not in meta:
            raise LLMWeightsError(
                f"{path}: a safetensors file without the {FORMAT!r} metadata, i.e. not a "
                f"converted LLM weights file (a Hugging Face model.safetensors?): {_CONVERT}")
        raise LLMWeightsError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r} "
                              f"({_CONVERT})")
    return meta


def load_llm_weights(path: str | Path, cfg: LLMConfig) -> dict[str, np.ndarray]:
    """Reads and checks a weights file against `cfg`: keys, shapes, dtypes and layer shape."""
    from safetensors.numpy import load_file

    path = Path(path)
    meta = read_llm_metadata(path)
    shape = json.loads(meta.get("shape", "{}"))
    if shape != _shape_meta(cfg):
        raise LLMWeightsError(f"{path}: written for layer shape {shape}, config has "
                              f"{_shape_meta(cfg)}")
    layers = json.loads(meta.get("source_layers", "[]"))
    if meta.get("kind") != "random" and list(layers) != list(cfg.layers):
        raise LLMWeightsError(f"{path}: holds source layers {layers}, config asks for "
                              f"{list(cfg.layers)}")
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="numpy") as f:  # numpy cannot read bf16: check first
            for k in f.keys():
                dtype = f.get_slice(k).get_dtype()
                if dtype != "F32":
                    raise LLMWeightsError(f"{path}: {k} has dtype {dtype}, expected float32 "
                                          "(F32)")
        tensors = load_file(str(path))
    except LLMWeightsError:
        raise
    except Exception as e:  # a truncated or damaged body
        raise LLMWeightsError(f"{path}: cannot read the tensors ({type(e).__name__}: {e}); "
                              f"the file is damaged: convert it again") from None
    check_llm_tensors(tensors, cfg, str(path))
    return tensors


def random_llm_weights(cfg: LLMConfig, seed: int = 0) -> dict[str, np.ndarray]:
    """Deterministic random weights in the file layout (N(0, 0.02) matrices and biases,
    unit norms), identical for both twins. Not PanguMotion: for tests and demos only."""
    rng = np.random.default_rng(seed)
    out = {}
    for k, shape in expected_llm_shapes(cfg).items():
        if k.endswith("layernorm.weight"):
            out[k] = np.ones(shape, np.float32)
        elif k.endswith(".bias"):
            out[k] = (0.02 * rng.standard_normal(shape)).astype(np.float32)
        else:
            out[k] = (0.02 * rng.standard_normal(shape)).astype(np.float32)
    return out


def file_sha256(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def resolve_llm_weights(cfg: LLMConfig, seed: int = 0) -> tuple[dict[str, np.ndarray], str]:
    """The tensors a model should load and their identity (sha256 of the file, or "random:<seed>").

    Raises LLMWeightsError when the config names no weights file.
    """
    if not cfg.enabled:
        return {}, ""
    if cfg.weights == "random":
        warnings.warn("llm.weights = 'random': the frozen block has random weights; "
                      "the result is not PanguMotion", stacklevel=2)
        return random_llm_weights(cfg, seed), f"random:{seed}"
    if not cfg.weights:
        raise LLMWeightsError(
            f"llm.kind = {cfg.kind!r} needs llm.weights: convert the checkpoint with "
            f"`parity convert {cfg.kind} --hf DIR --layers "
            f"{','.join(map(str, cfg.layers))} --out FILE` and pass --set llm.weights=FILE")
    return load_llm_weights(cfg.weights, cfg), file_sha256(cfg.weights)
