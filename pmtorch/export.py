"""ONNX export of the one-sub-scene stream step (`pmtorch export`, docs/DEPLOY.md).

Two graphs, written beside each other: `<out>` (e.g. model.onnx) is the step with memory, whose
inputs are the frame's fields (pmtorch.model.INPUT_FIELDS) followed by the previous step's
memory (`mem_<key>` for pmjax.model.MEMORY_KEYS' order); `<out stem>.first.onnx` is the first
frame of a stream, the frame's fields only. Both give `y_hat`, `pi`, `y_hat_others` and the new
memory (`new_<key>`), which the caller feeds back as the next step's `mem_<key>`. B is 1; the
agent and lane counts N and M are dynamic axes (`--static N,M` writes fixed shapes instead).
A JSON manifest `<out stem>.json` names inputs, outputs, dtypes and axes.

The export traces the reference tree (`model.fast = false`): the fast paths' data-dependent row
gathers do not trace to a graph, and the reference gives the same values
(tests/test_fast_paths.py).
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pmcore.config import Config

from .model import INPUT_FIELDS, PanguMotion

__all__ = ["MEMORY_KEYS", "OUTPUT_KEYS", "export_onnx", "graph_config", "onnx_paths",
           "StepGraph"]

MEMORY_KEYS = ("x_encoder", "x_valid", "x_type_mask", "origin", "theta", "timestamp",
               "x_mode", "glo_y_hat")
OUTPUT_KEYS = ("y_hat", "pi", "y_hat_others")

# axis letters of each frame field after B (pmcore.contract.BATCH_FIELDS without G)
_FIELD_AXES = {"x_positions_diff": "N T 2", "x_velocity_diff": "N T", "x_angles": "N T",
               "x_valid": "N T", "x_key_valid": "N", "x_centers": "N 2", "x_type": "N",
               "lane_positions": "M P 2", "lane_centers": "M 2", "lane_angles": "M",
               "lane_valid": "M P", "lane_key_valid": "M", "origin": "2", "theta": "",
               "timestamp": ""}
_MEMORY_AXES = {"x_encoder": "S D", "x_valid": "S", "x_type_mask": "S", "origin": "2",
                "theta": "", "timestamp": "", "x_mode": "K D", "glo_y_hat": "K F 2"}
_OUTPUT_AXES = {"y_hat": "K F 2", "pi": "K", "y_hat_others": "N1 F 2"}


def graph_config(cfg: Config) -> Config:
    """cfg with the fast paths off (the reference tree: the same outputs, static row counts)."""
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, fast=False))


def graph_model(model: PanguMotion) -> PanguMotion:
    """A copy of `model` on the CPU in float32 eval mode under graph_config (same weights)."""
    g = PanguMotion(graph_config(model.cfg))
    g.load_state_dict({k: v.detach().cpu() for k, v in model.state_dict().items()})
    g.llm_sha256 = model.llm_sha256
    return g.eval()


class StepGraph(nn.Module):
    """Flat positional inputs -> flat outputs, the form ONNX names: frame fields (and with
    memory, the memory arrays) -> y_hat, pi, y_hat_others, new memory."""

    def __init__(self, model: PanguMotion, with_memory: bool):
        super().__init__()
        self.model, self.with_memory = model, with_memory

    def forward(self, *args):
        frame = dict(zip(INPUT_FIELDS, args[:len(INPUT_FIELDS)]))
        memory = dict(zip(MEMORY_KEYS, args[len(INPUT_FIELDS):])) if self.with_memory else None
        out, mem = self.model(frame, memory)
        return tuple(out[k] for k in OUTPUT_KEYS) + tuple(mem[k] for k in MEMORY_KEYS)


def input_names(with_memory: bool) -> list[str]:
    return list(INPUT_FIELDS) + ([f"mem_{k}" for k in MEMORY_KEYS] if with_memory else [])


def output_names() -> list[str]:
    return list(OUTPUT_KEYS) + [f"new_{k}" for k in MEMORY_KEYS]


def onnx_paths(out: str | Path) -> dict[str, Path]:
    """{"step": <out>, "first": <stem>.first.onnx, "manifest": <stem>.json}."""
    out = Path(out)
    stem = out.with_suffix("") if out.suffix == ".onnx" else out
    return {"step": stem.with_suffix(".onnx"), "first": Path(f"{stem}.first.onnx"),
            "manifest": stem.with_suffix(".json")}


def example_frame(cfg: Config, n: int, m: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """A B = 1 frame of n agents and m lanes with every slot valid (the trace example)."""
    from pmcore.contract import BATCH_FIELDS

    rng = np.random.default_rng(seed)
    T, P = cfg.data.history_steps, cfg.data.lane_points
    sizes = {"N": n, "M": m, "T": T, "P": P}
    out = {}
    for k in INPUT_FIELDS:
        letters, dtype = BATCH_FIELDS[k]
        shape = [1] + [sizes.get(a, int(a) if a.isdigit() else None)
                       for a in letters.split()[2:]]
        if dtype == "bool":
            a = np.ones(shape, bool)
        elif dtype.startswith("int"):
            a = rng.integers(0, cfg.model.num_actor_types, shape).astype(dtype)
        else:
            a = rng.normal(size=shape).astype(dtype)
        out[k] = torch.from_numpy(a)
    out["timestamp"] = torch.tensor([3.0])
    return out


def _dynamic_shapes(with_memory: bool, n_dim, m_dim, s_dim):
    frame = tuple({0: None} | ({1: n_dim} if "N" in _FIELD_AXES[k][:1] else
                               {1: m_dim} if _FIELD_AXES[k][:1] == "M" else {})
                  for k in INPUT_FIELDS)
    if not with_memory:
        return frame
    mem = tuple({1: s_dim} if _MEMORY_AXES[k][:1] == "S" else {} for k in MEMORY_KEYS)
    return frame + mem


def _fix_batch(shapes):
    """B stays static (1): drop the placeholder entries for axis 0."""
    return tuple({a: d for a, d in s.items() if a != 0} or None for s in shapes)


def export_onnx(model: PanguMotion, out: str | Path, static: tuple[int, int] | None = None,
                opset: int = 18, weights: str = "") -> dict:
    """Writes the two step graphs and the manifest (module doc); returns the manifest."""
    import onnx  # noqa: F401  (the exporter needs it; a clear ImportError here)

    cfg = model.cfg
    g = graph_model(model)
    n, m = static if static else (max(8, cfg.data.agent_bucket), max(16, cfg.data.lane_bucket))
    frame = example_frame(cfg, n, m)
    with torch.no_grad():
        out0, mem0 = g(frame, None)
    # the memory example as its own tensors, a step earlier: torch.export treats one tensor
    # passed twice (new_memory["timestamp"] is frame["timestamp"]) as one input
    mem0 = {k: v.clone() for k, v in mem0.items()}
    mem0["timestamp"] -= 1.0
    mem0["origin"] -= 0.5
    mem0["theta"] -= 0.1
    mem_args = tuple(mem0[k] for k in MEMORY_KEYS)
    paths = onnx_paths(out)
    paths["step"].parent.mkdir(parents=True, exist_ok=True)
    dyn = None
    if static is None:
        N = torch.export.Dim("N", min=2, max=4096)
        M = torch.export.Dim("M", min=2, max=8192)
        S = torch.export.Dim("S_mem", min=4, max=12288)   # the previous frame's N + M
        dyn = {True: _fix_batch(_dynamic_shapes(True, N, M, S)),
               False: _fix_batch(_dynamic_shapes(False, N, M, S))}
    args_of = {False: tuple(frame[k] for k in INPUT_FIELDS)}
    args_of[True] = args_of[False] + mem_args
    for name, with_mem in (("first", False), ("step", True)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            prog = torch.onnx.export(
                StepGraph(g, with_mem), args_of[with_mem], dynamo=True,
                input_names=input_names(with_mem), output_names=output_names(),
                dynamic_shapes=(dyn[with_mem],) if dyn else None, opset_version=opset,
                external_data=False, verbose=False, report=False)
        prog.save(str(paths[name]), external_data=False)
    D, K, F = cfg.model.embed_dim, cfg.model.num_modes, cfg.data.future_steps
    sizes = {"B": 1, "T": cfg.data.history_steps, "P": cfg.data.lane_points, "D": D, "K": K,
             "F": F, "2": 2}
    if static:
        sizes.update(N=n, M=m, S=n + m, N1=n - 1)

    def spec(letters, dtype):
        return {"axes": ["B"] + letters.split(), "dtype": dtype,
                "shape": [sizes.get(a, a) for a in ["B"] + letters.split()]}

    from pmcore.contract import BATCH_FIELDS

    mem_dtype = {"x_valid": "bool", "x_type_mask": "bool"}
    manifest = {
        "format": "pangumotion-onnx-step/1", "config": cfg.name, "weights": weights,
        "llm_sha256": model.llm_sha256, "opset": opset,
        "graphs": {"first": paths["first"].name, "step": paths["step"].name},
        "shapes": "static" if static else ("dynamic N, M (S = N + M, N1 = N - 1); the memory's "
                                            "S is the previous frame's N + M"),
        "inputs": {k: spec(_FIELD_AXES[k], BATCH_FIELDS[k][1]) for k in INPUT_FIELDS},
        "memory_inputs": {f"mem_{k}": spec(_MEMORY_AXES[k], mem_dtype.get(k, "float32"))
                          for k in MEMORY_KEYS},
        "outputs": {**{k: spec(_OUTPUT_AXES[k], "float32") for k in OUTPUT_KEYS},
                    **{f"new_{k}": spec(_MEMORY_AXES[k], mem_dtype.get(k, "float32"))
                       for k in MEMORY_KEYS}},
        "feed_back": {f"new_{k}": f"mem_{k}" for k in MEMORY_KEYS},
        "graph_config": {"model.fast": False},
    }
    paths["manifest"].write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest

