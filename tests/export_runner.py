"""Runs an exported stream step without the project (tests/test_export.py runs it in a fresh
interpreter): `python export_runner.py onnx|jax ARTEFACT DIR N` reads DIR/frame{g}.npz for
g < N, steps them as one stream (the first frame on the memory-less graph, the others with the
memory fed back) and writes DIR/outputs.npz. Importing pmcore, pmtorch, pmjax, parity or torch
raises here, so only onnxruntime (or jax) and numpy can run the artefact."""

import importlib.abc
import json
import sys
from pathlib import Path

BLOCKED = {"pmcore", "pmtorch", "pmjax", "parity", "torch"}


class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name} must not be imported to run an exported artefact")
        return None


sys.meta_path.insert(0, _Block())

import numpy as np  # noqa: E402


def run_onnx(path: Path, frames):
    import onnxruntime as ort

    manifest = json.loads(path.with_suffix(".json").read_text())
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = {k: ort.InferenceSession(str(path.parent / manifest["graphs"][k]), opts,
                                    providers=["CPUExecutionProvider"]) for k in ("first", "step")}
    memory, outs = None, []
    for fr in frames:
        s = sess["first" if memory is None else "step"]
        feed = {i.name: fr[i.name] for i in s.get_inputs() if not i.name.startswith("mem_")}
        if memory is not None:
            feed.update(memory)
        res = dict(zip([o.name for o in s.get_outputs()], s.run(None, feed)))
        memory = {manifest["feed_back"][k]: v for k, v in res.items() if k.startswith("new_")}
        outs.append({k: res[k] for k in ("y_hat", "pi", "y_hat_others")})
    return outs


def run_jax(folder: Path, frames):
    import jax

    manifest = json.loads((folder / "manifest.json").read_text())
    first, step = (jax.export.deserialize(bytearray((folder / manifest["files"][k]).read_bytes()))
                   for k in ("first", "step"))
    memory, outs = None, []
    for fr in frames:
        fr = {k: fr[k] for k in manifest["frame"]}
        out, memory = first.call(fr) if memory is None else step.call(fr, memory)
        outs.append({k: np.asarray(v) for k, v in out.items()})
    return outs


def main(kind: str, artefact: str, folder: str, n: str) -> None:
    d = Path(folder)
    frames = []
    for g in range(int(n)):
        with np.load(d / f"frame{g}.npz") as z:
            frames.append({k: z[k] for k in z.files})
    outs = (run_onnx if kind == "onnx" else run_jax)(Path(artefact), frames)
    np.savez(d / "outputs.npz", **{f"{g}.{k}": v for g, o in enumerate(outs)
                                   for k, v in o.items()})


if __name__ == "__main__":
    main(*sys.argv[1:])
