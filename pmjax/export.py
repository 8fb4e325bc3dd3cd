"""`jax.export` of the one-sub-scene stream step (`pmjax export`, docs/DEPLOY.md).

Writes into a folder: `first.jaxexport` (the first frame of a stream: frame -> outputs, new
memory) and `step.jaxexport` (frame, memory -> outputs, new memory), the serialized
`jax.export.Exported` (StableHLO and the calling convention; the weights are constants inside),
and `manifest.json`. The frame and memory are dicts of arrays, keyed as pmtorch.model's
INPUT_FIELDS and pmjax.model.MEMORY_KEYS; the outputs are (dict y_hat / pi / y_hat_others, dict
memory). B is 1 and N, M are fixed per file pair: `--shape NxM` picks them (repeatable, one
subfolder `n<N>_m<M>` per shape; the default is one pair at the builder's minimum buckets).

Reload with jax alone (no project import):

    exp = jax.export.deserialize(open("first.jaxexport", "rb").read())
    out, memory = exp.call(frame)
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
from flax import nnx

from pmcore.config import Config

from .model import PanguMotion

__all__ = ["export_steps", "load_steps", "frame_spec", "FILES"]

FILES = {"first": "first.jaxexport", "step": "step.jaxexport"}

INPUT_FIELDS = ("x_positions_diff", "x_velocity_diff", "x_angles", "x_valid", "x_key_valid",
                "x_centers", "x_type", "lane_positions", "lane_centers", "lane_angles",
                "lane_valid", "lane_key_valid", "origin", "theta", "timestamp")


def frame_spec(cfg: Config, n: int, m: int) -> dict[str, jax.ShapeDtypeStruct]:
    """The B = 1 frame of n agents and m lanes (pmcore.contract.BATCH_FIELDS without G)."""
    from pmcore.contract import BATCH_FIELDS

    sizes = {"N": n, "M": m, "T": cfg.data.history_steps, "P": cfg.data.lane_points}
    out = {}
    for k in INPUT_FIELDS:
        letters, dtype = BATCH_FIELDS[k]
        shape = (1,) + tuple(sizes[a] if a in sizes else int(a) for a in letters.split()[2:])
        out[k] = jax.ShapeDtypeStruct(shape, np.dtype(dtype))
    return out


def export_steps(model: PanguMotion, cfg: Config, out: str | Path, n: int, m: int,
                 weights: str = "") -> dict:
    """Writes first.jaxexport, step.jaxexport and manifest.json for one (n, m) into `out`."""
    graphdef, state = nnx.split(model)

    def first(frame):
        return nnx.merge(graphdef, state)(frame, None)

    def step(frame, memory):
        return nnx.merge(graphdef, state)(frame, memory)

    spec = frame_spec(cfg, n, m)
    mem_spec = jax.eval_shape(first, spec)[1]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    exp_first = jax.export.export(jax.jit(first))(spec)
    exp_step = jax.export.export(jax.jit(step))(spec, mem_spec)
    (out / FILES["first"]).write_bytes(exp_first.serialize())
    (out / FILES["step"]).write_bytes(exp_step.serialize())

    def describe(tree):
        return {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in tree.items()}

    outs = jax.eval_shape(first, spec)[0]
    manifest = {"format": "pangumotion-jax-export/1", "config": cfg.name, "weights": weights,
                "llm_identity": model.llm_identity, "jax": jax.__version__,
                "platforms": list(exp_first.platforms), "files": FILES,
                "frame": describe(spec), "memory": describe(mem_spec),
                "outputs": describe(outs),
                "call": {"first": "exp.call(frame) -> (outputs, memory)",
                         "step": "exp.call(frame, memory) -> (outputs, memory)"}}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def load_steps(folder: str | Path):
    """(first, step) deserialized Exported of a folder written by export_steps."""
    folder = Path(folder)
    return tuple(jax.export.deserialize(bytearray((folder / FILES[k]).read_bytes()))
                 for k in ("first", "step"))

