"""Upstream Lightning checkpoints (RealMotion, RealMotion_I, RealMotion_pangu(_I),
RealMotion_llama(_I)) -> pmtorch state_dict (UPSTREAM_SPEC B.1, C; ../shared/data/upstream).

Upstream keys are `model.` + network key. Each rule below turns one upstream name into ours;
a fused q/k/v projection is split into thirds (rows [0, d) = q, [d, 2d) = k, [2d, 3d) = v, as
both nn.MultiheadAttention and NATTEN's qkv lay them out), and a kernel-size-1 Conv1d weight
(O, I, 1) becomes a Linear weight (O, I). After mapping, the key set must equal the pmtorch
model's exactly (missing and unexpected keys are named) and every shape must match.
Checkpoints are read with torch.load(weights_only=True): no pickled code runs.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from parity.sources import SourceError

__all__ = ["UpstreamError", "RULES", "map_key", "map_state_dict", "read_upstream",
           "load_into_torch", "convert_checkpoint", "frames_from_upstream", "UPSTREAM_INPUTS"]


class UpstreamError(SourceError):
    """An upstream checkpoint whose keys or shapes do not fit the target model."""


_LLM = {  # upstream frozen-block names -> ours (after the llm.layers.{j}. prefix)
    "self_attn.o_proj.": "self_attn.out_proj.",
    "attention.wq.": "self_attn.q_proj.", "attention.wk.": "self_attn.k_proj.",
    "attention.wv.": "self_attn.v_proj.", "attention.wo.": "self_attn.out_proj.",
    "feed_forward.w1.": "mlp.gate_proj.", "feed_forward.w3.": "mlp.up_proj.",
    "feed_forward.w2.": "mlp.down_proj.",
    "attention_norm.": "input_layernorm.", "ffn_norm.": "post_attention_layernorm.",
}

# (pattern, replacement, kind); kind: "same", "conv1" (squeeze k=1), "qkv" (split into three)
RULES: list[tuple[str, str, str]] = [
    (r"^hist_embed\.embed\.proj\.(weight|bias)$", r"hist_embed.embed.\1", "same"),
    (r"^(hist_embed\.levels\.\d+\.blocks\.\d+\.attn)\.qkv\.(weight|bias)$", r"\1.{p}_proj.\2", "qkv"),
    (r"^(hist_embed\.levels\.\d+\.blocks\.\d+\.attn)\.proj\.(weight|bias)$", r"\1.out_proj.\2", "same"),
    (r"^hist_embed\.norm(\d+)\.(weight|bias)$", r"hist_embed.norms.\1.\2", "same"),
    (r"^lane_embed\.(first|second)_conv\.0\.(weight|bias)$", r"lane_embed.\1_conv.fc1.\2", "conv1"),
    (r"^lane_embed\.(first|second)_conv\.1\.(\w+)$", r"lane_embed.\1_conv.norm.\2", "same"),
    (r"^lane_embed\.(first|second)_conv\.3\.(weight|bias)$", r"lane_embed.\1_conv.fc2.\2", "conv1"),
    (r"^(pos_embed|traj_embed)\.0\.(weight|bias)$", r"\1.fc1.\2", "same"),
    (r"^(pos_embed|traj_embed)\.2\.(weight|bias)$", r"\1.fc2.\2", "same"),
    (r"^(.*\.attn)\.in_proj_(weight|bias)$", r"\1.{p}_proj.\2", "qkv"),
    (r"^(decoder\.loc|decoder\.pi|stream_loc)\.0\.(weight|bias)$", r"\1.fc1.\2", "same"),
    (r"^(decoder\.loc|decoder\.pi|stream_loc)\.2\.(weight|bias)$", r"\1.fc2.\2", "same"),
    (r"^(decoder\.loc|decoder\.pi|stream_loc)\.4\.(weight|bias)$", r"\1.fc3.\2", "same"),
    (r"^dense_predictor\.0\.(weight|bias)$", r"dense_predictor.fc1.\1", "same"),
    (r"^dense_predictor\.2\.(weight|bias)$", r"dense_predictor.fc2.\1", "same"),
    (r"^(scene_interact|traj_interact)\.mln\.reduce\.0\.(weight|bias)$", r"\1.mln.reduce.\2", "same"),
    (r"^(pangu|llama)_dim_mapper1\.weight$", r"llm_in.weight", "same"),
    (r"^(pangu|llama)_dim_mapper2\.weight$", r"llm_out.weight", "same"),
    (r"^(pangu|llama)\.norm\.weight$", r"llm.norm.weight", "same"),
    (r"^(pangu|llama)\.layers\.(\d+)\.(.+)$", r"llm.layers.\2.\3", "llm"),
]


def map_key(key: str) -> tuple[str | list[str], str]:
    """Upstream network key -> (our key, or [q, k, v] keys for a fused projection; kind).
    Keys no rule names keep their name (the final key-set check refuses unknown ones)."""
    for pat, rep, kind in RULES:
        m = re.match(pat, key)
        if not m:
            continue
        out = m.expand(rep)
        if kind == "qkv":
            return [out.replace("{p}", p) for p in ("q", "k", "v")], kind
        if kind == "llm":
            for a, b in _LLM.items():
                if a in out:
                    out = out.replace(a, b)
                    break
        return out, kind
    return key, "same"


def map_state_dict(upstream: dict, target_shapes: dict[str, tuple]) -> dict:
    """Upstream network state_dict (no `model.` prefix) -> our keys, checked against
    `target_shapes` {our key: shape}: every target assigned exactly once, shapes equal."""
    out, origin = {}, {}
    for key, t in upstream.items():
        new, kind = map_key(key)
        if kind == "qkv":
            if t.shape[0] % 3:
                raise UpstreamError(f"{key}: fused q/k/v with {t.shape[0]} rows, not a multiple of 3")
            parts = dict(zip(new, t.chunk(3, dim=0)))
        elif kind == "conv1":
            if t.dim() == 3 and t.shape[-1] != 1:
                raise UpstreamError(f"{key}: expected a kernel-size-1 Conv1d, got shape {tuple(t.shape)}")
            parts = {new: t[..., 0] if t.dim() == 3 else t}
        else:
            parts = {new: t}
        for k, v in parts.items():
            if k in out:
                raise UpstreamError(f"{key} and {origin[k]} both map to {k}")
            out[k], origin[k] = v, key
    missing = sorted(set(target_shapes) - set(out))
    unexpected = sorted(origin[k] for k in set(out) - set(target_shapes))
    if missing or unexpected:
        raise UpstreamError(f"upstream checkpoint vs model: missing {missing[:12]}"
                            f"{' ...' if len(missing) > 12 else ''} ({len(missing)}); "
                            f"unexpected upstream keys {unexpected[:12]}"
                            f"{' ...' if len(unexpected) > 12 else ''} ({len(unexpected)})")
    for k, v in out.items():
        if tuple(v.shape) != tuple(target_shapes[k]):
            raise UpstreamError(f"{origin[k]} -> {k}: shape {tuple(v.shape)}, model has "
                                f"{tuple(target_shapes[k])}")
    return out


def read_upstream(path: str | Path) -> dict:
    """The network state_dict of a Lightning checkpoint (`state_dict`, keys `model.*`), or of
    a bare state dict; tensors only."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise UpstreamError(f"{path} does not exist")
    try:
        ck = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # an unpickling refusal names the offending global
        raise UpstreamError(f"{path}: not loadable with torch.load(weights_only=True): {e}") from None
    sd = ck.get("state_dict", ck) if isinstance(ck, dict) else None
    if not isinstance(sd, dict) or not sd:
        raise UpstreamError(f"{path}: no state_dict in the checkpoint")
    keys = list(sd)
    if all(k.startswith("model.") for k in keys):
        sd = {k[len("model."):]: v for k, v in sd.items()}
    elif any(k.startswith("model.") for k in keys):
        odd = [k for k in keys if not k.startswith("model.")][:5]
        raise UpstreamError(f"{path}: keys without the Lightning prefix 'model.': {odd}")
    return {k: v for k, v in sd.items() if isinstance(v, torch.Tensor)}


def load_into_torch(model, upstream: dict) -> None:
    """Loads an upstream network state_dict into a pmtorch PanguMotion (strict)."""
    import torch

    target = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    mapped = map_state_dict(upstream, target)
    if "llm.norm.weight" in mapped and not torch.all(mapped["llm.norm.weight"] == 1):
        raise UpstreamError("llm.norm.weight (pangu/llama .norm.weight) is not all ones; the "
                            "model fixes the block's final RMSNorm weight at one")
    ref = model.state_dict()
    model.load_state_dict({k: v.to(ref[k].dtype) for k, v in mapped.items()}, strict=True)


def convert_checkpoint(ckpt, dst, config: str, overrides=(), framework: str = "torch") -> Path:
    """`parity convert upstream`: writes a pmtorch checkpoint (or pmjax with framework="jax"),
    plus `<dst>.llm.safetensors` with the frozen block when the model has one."""
    from pmcore.config import load_config
    from pmcore.llm_weights import file_sha256, save_llm_weights
    from pmtorch.model import PanguMotion

    cfg = load_config(config, list(overrides))
    upstream = read_upstream(ckpt)
    model = PanguMotion(cfg)
    load_into_torch(model, upstream)
    dst = Path(dst)
    if cfg.llm.enabled:
        llm = {k[len("llm."):]: v.detach().numpy() for k, v in model.state_dict().items()
               if k.startswith("llm.layers.")}
        wpath = save_llm_weights(dst.with_name(dst.name + ".llm.safetensors"), llm, cfg.llm,
                                 kind=cfg.llm.kind, source_layers=list(cfg.llm.layers),
                                 source_config={"upstream_checkpoint": Path(ckpt).name})
        model.llm_sha256 = file_sha256(wpath)
        model.cfg = dataclasses.replace(cfg, llm=dataclasses.replace(cfg.llm, weights=str(wpath)))
    meta = {"step": 0, "source": f"upstream:{Path(ckpt).name}"}
    if framework == "torch":
        from pmtorch.checkpoint import save_checkpoint

        return Path(save_checkpoint(dst, model, None, meta=meta))
    from parity import ckpt

    return ckpt.save_jax_checkpoint(model, dst, meta)


# Upstream's batch keys (Av2Dataset + collate_fn, one dict per frame) -> ours
# (pmcore.contract.BATCH_FIELDS); x_type is upstream's x_attr[..., 2].
UPSTREAM_INPUTS = {
    "x_positions": "x_positions", "x_positions_diff": "x_positions_diff",
    "x_velocity_diff": "x_velocity_diff", "x_angles": "x_angles", "x_valid": "x_valid_mask",
    "x_key_valid": "x_key_valid_mask", "x_centers": "x_centers",
    "lane_positions": "lane_positions", "lane_centers": "lane_centers",
    "lane_angles": "lane_angles", "lane_valid": "lane_valid_mask",
    "lane_key_valid": "lane_key_valid_mask", "origin": "origin", "theta": "theta",
    "timestamp": "timestamp", "target": "target", "target_valid": "target_mask",
}


def frames_from_upstream(arrays: dict) -> list[dict]:
    """Upstream's batches, keyed `f<frame>.<upstream key>` (each frame padded to its own batch
    maximum, as upstream pads), as our per-frame dicts in frame order (targets only where
    upstream has them). A missing key is named."""
    import numpy as np

    frames = sorted({int(k.split(".", 1)[0][1:]) for k in arrays
                     if re.match(r"^f\d+\.", k)})
    if not frames:
        raise UpstreamError("no 'f<frame>.<key>' arrays: not an upstream batch")
    out = []
    for g in frames:
        def get(key, g=g):
            k = f"f{g}.{key}"
            if k not in arrays:
                raise UpstreamError(f"upstream batch: frame {g} has no {key!r}")
            return arrays[k]
        f = {ours: get(theirs) for ours, theirs in UPSTREAM_INPUTS.items()
             if not (ours.startswith("target") and f"f{g}.{theirs}" not in arrays)}
        f["x_type"] = np.asarray(get("x_attr")[..., 2], np.int32)
        out.append(f)
    return out
