"""Training checkpoints: safetensors (model, optimizer state, RNG) + a JSON sidecar.

`<dir>/<name>.safetensors` holds `model/<state_dict key>` (the frozen LLM block excluded: the
sidecar records its weights' sha256 instead), `optim/<param index>/<state>` and `rng/torch`.
`<dir>/<name>.json` holds step, epoch, batch position, config, data-order seed, LLM sha256,
metrics and the optimizer's param groups. `restore` is strict: a missing or unexpected key, a
shape mismatch or a different LLM weights file is an error that names it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from pmcore.config import config_to_dict

__all__ = ["CheckpointError", "FORMAT", "save_checkpoint", "restore_checkpoint", "BestK",
           "model_state", "copy_checkpoint"]

FORMAT = "pmtorch-ckpt-v1"


class CheckpointError(ValueError):
    """A checkpoint that does not fit the model or the format."""


def _paths(path) -> tuple[Path, Path]:
    """(json, safetensors) of a checkpoint named by `path`, with or without either suffix."""
    s = str(path)
    for suf in (".json", ".safetensors"):
        if s.endswith(suf):
            s = s[: -len(suf)]
    return Path(s + ".json"), Path(s + ".safetensors")


def _unwrap(model):
    return getattr(model, "module", model)


def model_state(model) -> dict[str, torch.Tensor]:
    """state_dict without the frozen LLM block (`llm.*`)."""
    return {k: v for k, v in _unwrap(model).state_dict().items() if not k.startswith("llm.")}


def save_checkpoint(path: str | Path, model, optimizer=None, meta: dict | None = None) -> Path:
    """Writes `path`.safetensors and `path`.json (path without suffix); returns the json path."""
    jpath, spath = _paths(path)
    jpath.parent.mkdir(parents=True, exist_ok=True)
    m = _unwrap(model)
    tensors = {f"model/{k}": v.detach().cpu().contiguous() for k, v in model_state(m).items()}
    groups = []
    if optimizer is not None:
        sd = optimizer.state_dict()
        for i, st in sd["state"].items():
            for name, v in st.items():
                t = v if torch.is_tensor(v) else torch.tensor(v)
                tensors[f"optim/{i}/{name}"] = t.detach().cpu().contiguous()
        groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()}
                  for g in sd["param_groups"]]
    tensors["rng/torch"] = torch.get_rng_state()
    side = {"format": FORMAT, "config": config_to_dict(m.cfg), "llm_sha256": m.llm_sha256,
            "optimizer_groups": groups, **(meta or {})}
    for p, write in ((spath, lambda t: save_file(tensors, str(t))),
                     (jpath, lambda t: t.write_text(json.dumps(side, indent=1, sort_keys=True)))):
        tmp = p.with_name(p.name + ".partial")
        write(tmp)
        tmp.replace(p)
    return jpath


def restore_checkpoint(path: str | Path, model, optimizer=None, restore_rng: bool = True) -> dict:
    """Loads a checkpoint into `model` (and `optimizer`); returns the sidecar dict."""
    jpath, spath = _paths(path)
    for p in (jpath, spath):
        if not p.is_file():
            raise CheckpointError(f"checkpoint file {p} does not exist")
    side = json.loads(jpath.read_text())
    if side.get("format") != FORMAT:
        raise CheckpointError(f"{jpath}: format {side.get('format')!r}, expected {FORMAT!r}")
    m = _unwrap(model)
    if side.get("llm_sha256", "") != m.llm_sha256:
        raise CheckpointError(
            f"{jpath}: trained with LLM weights {side.get('llm_sha256')!r}, the model has "
            f"{m.llm_sha256!r} (pass the same --set llm.weights=FILE)")
    tensors = load_file(str(spath))
    ms = {k[6:]: v for k, v in tensors.items() if k.startswith("model/")}
    want = model_state(m)
    missing, extra = sorted(set(want) - set(ms)), sorted(set(ms) - set(want))
    if missing or extra:
        raise CheckpointError(f"{spath}: in model but not in checkpoint {missing}; in "
                              f"checkpoint but not in model {extra}")
    for k, v in want.items():
        if tuple(v.shape) != tuple(ms[k].shape):
            raise CheckpointError(f"{spath}: {k} has shape {tuple(ms[k].shape)}, model "
                                  f"expects {tuple(v.shape)}")
    m.load_state_dict(ms, strict=False)
    if optimizer is not None and side.get("optimizer_groups"):  # absent: a weights-only file
        state: dict[int, dict] = {}
        for k, v in tensors.items():
            if k.startswith("optim/"):
                _, i, name = k.split("/", 2)
                state.setdefault(int(i), {})[name] = v
        groups = side["optimizer_groups"]
        for g in groups:
            if "betas" in g:
                g["betas"] = tuple(g["betas"])
        try:
            optimizer.load_state_dict({"state": state, "param_groups": groups})
        except (ValueError, KeyError) as e:
            raise CheckpointError(f"{spath}: optimizer state does not fit: {e}") from None
    if restore_rng and "rng/torch" in tensors:
        torch.set_rng_state(tensors["rng/torch"])
    return side


class BestK:
    """Keeps the k checkpoints with the lowest metric (minADE6) in `dir`, listed in best.json."""

    def __init__(self, directory: str | Path, k: int, metric: str = "minADE6"):
        self.dir, self.k, self.metric = Path(directory), k, metric
        self.index = self.dir / "best.json"
        self.entries: list[dict] = (json.loads(self.index.read_text())
                                    if self.index.exists() else [])

    def consider(self, value: float, name: str, model, optimizer=None, meta=None) -> bool:
        """Saves `name` if it is among the k best so far; drops the one it displaces."""
        if self.k <= 0:
            return False
        worst = max(self.entries, key=lambda e: e["value"]) if self.entries else None
        if len(self.entries) >= self.k and value >= worst["value"]:
            return False
        save_checkpoint(self.dir / name, model, optimizer, {**(meta or {}), self.metric: value})
        self.entries.append({"name": name, "value": float(value)})
        if len(self.entries) > self.k:
            self.entries.remove(worst)
            for p in _paths(self.dir / worst["name"]):
                p.unlink(missing_ok=True)
        self.entries.sort(key=lambda e: e["value"])
        self.index.write_text(json.dumps(self.entries, indent=1))
        return True

    @property
    def best(self) -> Path | None:
        return self.dir / self.entries[0]["name"] if self.entries else None


def copy_checkpoint(src: str | Path, dst: str | Path) -> None:
    for a, b in zip(_paths(src), _paths(dst)):
        shutil.copyfile(a, b)
