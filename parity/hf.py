"""Source LLM checkpoints -> the pmcore.llm_weights file (PANGU_LAYER.md 3, 4; UPSTREAM_SPEC C.3).

Three sources, one tensor table each (our suffix -> source suffix), for any list of layers:

    pangu  HF openPangu-Embedded-1B   model.layers.{i}.<HF name>    config.json
    llama  HF LLaMA-7B                model.layers.{i}.<HF name>    config.json
    meta   Meta LLaMA-7B              layers.{i}.<Meta name>        params.json, consolidated.*.pth

Our file key is `layers.{j}.<our name>` with j the position in the requested list. Nothing else
is read: `rotary_emb.inv_freq`, `rope.freqs`, embeddings and the final norm are ignored. The
HF q/k row permutation (done for rotate-half RoPE) does not change a layer used without RoPE.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from pmcore.config import LLMConfig
from pmcore.llm_weights import expected_llm_shapes, file_sha256, save_llm_weights
from parity.sources import SourceError, TorchReader, open_hf_dir

__all__ = ["ConvertError", "SourceSpec", "PANGU", "LLAMA", "HF_NAMES", "META_NAMES",
           "check_hf_config", "meta_spec_check", "convert_hf", "convert_meta", "convert_tensors"]


class ConvertError(SourceError):
    """A source checkpoint or config that does not match what the converter expects."""


@dataclasses.dataclass(frozen=True)
class SourceSpec:
    """The source model a converter accepts (values asserted against config.json)."""

    kind: str
    architecture: str
    hidden_size: int
    num_layers: int
    num_heads: int
    num_kv_heads: int
    intermediate_size: int
    bias: bool
    rms_eps: float

    def llm_config(self, layers) -> LLMConfig:
        return LLMConfig(kind=self.kind, layers=tuple(layers), hidden_size=self.hidden_size,
                         intermediate_size=self.intermediate_size, num_heads=self.num_heads,
                         num_kv_heads=self.num_kv_heads,
                         head_dim=self.hidden_size // self.num_heads, bias=self.bias,
                         rms_eps=self.rms_eps, num_source_layers=self.num_layers)


PANGU = SourceSpec("pangu", "PanguEmbeddedForCausalLM", 1536, 26, 12, 6, 6144, True, 1e-5)
LLAMA = SourceSpec("llama", "LlamaForCausalLM", 4096, 32, 32, 32, 11008, False, 1e-6)

_OURS = ["input_layernorm.weight", "self_attn.q_proj.weight", "self_attn.q_proj.bias",
         "self_attn.k_proj.weight", "self_attn.k_proj.bias", "self_attn.v_proj.weight",
         "self_attn.v_proj.bias", "self_attn.out_proj.weight", "self_attn.out_proj.bias",
         "post_attention_layernorm.weight", "mlp.gate_proj.weight", "mlp.up_proj.weight",
         "mlp.down_proj.weight"]
HF_NAMES = {k: k.replace("self_attn.out_proj", "self_attn.o_proj") for k in _OURS}
META_NAMES = {
    "input_layernorm.weight": "attention_norm.weight",
    "self_attn.q_proj.weight": "attention.wq.weight", "self_attn.k_proj.weight": "attention.wk.weight",
    "self_attn.v_proj.weight": "attention.wv.weight", "self_attn.out_proj.weight": "attention.wo.weight",
    "post_attention_layernorm.weight": "ffn_norm.weight",
    "mlp.gate_proj.weight": "feed_forward.w1.weight", "mlp.up_proj.weight": "feed_forward.w3.weight",
    "mlp.down_proj.weight": "feed_forward.w2.weight",
}


def _field(where: str, name: str, got, want) -> None:
    ok = (math.isclose(got, want, rel_tol=1e-9) if isinstance(want, float) and
          isinstance(got, (int, float)) and not isinstance(got, bool) else got == want)
    if not ok:
        raise ConvertError(f"{where}: {name} = {got!r}, expected {want!r}")


def check_hf_config(cfg: dict, spec: SourceSpec, where: str) -> None:
    """Asserts the HF config.json fields that fix the layer shape; names the first wrong one."""
    arch = cfg.get("architectures")
    if not isinstance(arch, list) or spec.architecture not in arch:
        raise ConvertError(f"{where}: architectures = {arch!r}, expected [{spec.architecture!r}]")
    _field(where, "hidden_size", cfg.get("hidden_size"), spec.hidden_size)
    _field(where, "num_hidden_layers", cfg.get("num_hidden_layers"), spec.num_layers)
    _field(where, "num_attention_heads", cfg.get("num_attention_heads"), spec.num_heads)
    _field(where, "num_key_value_heads",
           cfg.get("num_key_value_heads", cfg.get("num_attention_heads")), spec.num_kv_heads)
    _field(where, "intermediate_size", cfg.get("intermediate_size"), spec.intermediate_size)
    _field(where, "rms_norm_eps", cfg.get("rms_norm_eps"), spec.rms_eps)
    head_dim = spec.hidden_size // spec.num_heads
    if cfg.get("head_dim") is not None:
        _field(where, "head_dim", cfg["head_dim"], head_dim)
    if spec.kind == "pangu":
        _field(where, "bias", cfg.get("bias"), spec.bias)
    else:
        _field(where, "attention_bias", cfg.get("attention_bias", False), spec.bias)
        _field(where, "mlp_bias", cfg.get("mlp_bias", False), False)


def meta_spec_check(params: dict, spec: SourceSpec, where: str) -> None:
    """Asserts a Meta params.json against `spec` (FFN width from multiple_of, as in Meta's code)."""
    _field(where, "dim", params.get("dim"), spec.hidden_size)
    _field(where, "n_layers", params.get("n_layers"), spec.num_layers)
    _field(where, "n_heads", params.get("n_heads"), spec.num_heads)
    _field(where, "n_kv_heads", params.get("n_kv_heads") or params.get("n_heads"), spec.num_kv_heads)
    _field(where, "norm_eps", params.get("norm_eps"), spec.rms_eps)
    mult = params.get("multiple_of", 256)
    hidden = int(2 * 4 * spec.hidden_size / 3)
    if params.get("ffn_dim_multiplier"):
        hidden = int(params["ffn_dim_multiplier"] * hidden)
    _field(where, "FFN hidden (from multiple_of)", mult * ((hidden + mult - 1) // mult),
           spec.intermediate_size)


def _check_layers(layers, spec: SourceSpec) -> list[int]:
    layers = [int(i) for i in layers]
    if not layers:
        raise ConvertError("--layers must name at least one layer")
    bad = [i for i in layers if not 0 <= i < spec.num_layers]
    if bad:
        raise ConvertError(f"layer(s) {bad} out of range 0..{spec.num_layers - 1} "
                           f"({spec.kind} has {spec.num_layers} layers)")
    if len(set(layers)) != len(layers):
        raise ConvertError(f"--layers {layers} repeats a layer")
    return layers


def convert_tensors(reader, spec: SourceSpec, layers, prefix: str, names: dict[str, str]
                    ) -> tuple[dict[str, np.ndarray], LLMConfig]:
    """Reads the requested layers through `names` (our suffix -> source suffix); checks that every
    source key exists with the expected shape and a float dtype before reading any data."""
    layers = _check_layers(layers, spec)
    cfg = spec.llm_config(layers)
    want = expected_llm_shapes(cfg)
    src_of = {}
    for ours in want:
        j, suffix = ours.split(".", 2)[1], ours.split(".", 2)[2]
        src_of[ours] = prefix.format(i=layers[int(j)]) + names[suffix]
    missing = [s for s in src_of.values() if s not in reader]
    if missing:
        raise ConvertError(f"{reader.where}: missing tensor(s) {missing[:8]}"
                           f"{' ...' if len(missing) > 8 else ''} ({len(missing)} of {len(want)})")
    for ours, src in src_of.items():
        if reader.shape(src) != want[ours]:
            raise ConvertError(f"{reader.where}: {src} has shape {reader.shape(src)}, "
                               f"expected {want[ours]}")
        if reader.dtype(src).upper() not in ("BF16", "F16", "F32", "BFLOAT16", "FLOAT16", "FLOAT32"):
            raise ConvertError(f"{reader.where}: {src} has dtype {reader.dtype(src)}, "
                               "expected a float type")
    return {ours: reader.read(src) for ours, src in src_of.items()}, cfg


def _sha(reader) -> dict[str, str]:
    return {p.name: file_sha256(p) for p in sorted(reader.files_read)}


def convert_hf(hf_dir, layers, out, spec: SourceSpec = PANGU) -> Path:
    """HF directory (config.json + safetensors, sharded or not, or .bin) -> weights file."""
    hf_dir = Path(hf_dir)
    cfg_path = hf_dir / "config.json"
    if not cfg_path.is_file():
        raise ConvertError(f"{cfg_path} does not exist")
    try:
        source_cfg = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as e:
        raise ConvertError(f"{cfg_path}: not valid JSON: {e}") from None
    check_hf_config(source_cfg, spec, str(cfg_path))
    _check_layers(layers, spec)
    reader = open_hf_dir(hf_dir)
    tensors, cfg = convert_tensors(reader, spec, layers, "model.layers.{i}.", HF_NAMES)
    return save_llm_weights(out, tensors, cfg, kind=spec.kind, source_layers=list(cfg.layers),
                            source_config=source_cfg, source_sha256=_sha(reader))


def convert_meta(meta_dir, layers, out, spec: SourceSpec = LLAMA) -> Path:
    """Meta LLaMA directory (params.json + consolidated.00.pth) -> weights file."""
    meta_dir = Path(meta_dir)
    p = meta_dir / "params.json"
    if not p.is_file():
        raise ConvertError(f"{p} does not exist")
    params = json.loads(p.read_text())
    meta_spec_check(params, spec, str(p))
    _check_layers(layers, spec)
    shards = sorted(meta_dir.glob("consolidated.*.pth"))
    if len(shards) != 1:
        raise ConvertError(f"{meta_dir}: expected one consolidated.*.pth (model-parallel shards "
                           f"are not supported), found {[s.name for s in shards]}")
    reader = TorchReader(shards, str(shards[0]))
    names = {k: v for k, v in META_NAMES.items()}
    tensors, cfg = convert_tensors(reader, spec, layers, "layers.{i}.", names)
    return save_llm_weights(out, tensors, cfg, kind=spec.kind, source_layers=list(cfg.layers),
                            source_config=params, source_sha256=_sha(reader))
