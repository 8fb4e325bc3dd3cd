"""Training checkpoints: safetensors (model, optimizer state, RNG) + a JSON sidecar.

`<dir>/<name>.safetensors` holds `model/<state_dict key>` (the frozen LLM block excluded: the
sidecar records its weights' sha256 instead), `optim/<param index>/<state>` and `rng/torch`.
`<dir>/<name>.json` holds step, epoch, batch position, config, data-order seed, LLM sha256,
metrics, the optimizer's param groups and the sha256 of the safetensors file. `restore` is
strict: a missing or unexpected key, a shape mismatch, a different LLM weights file, a
safetensors file whose sha256 is not the sidecar's (truncated, damaged, or a save cut short
between the two files) or a tensor holding NaN or infinity is an error that names it.

Both files are written to a temporary name, fsynced and renamed, the safetensors file first.
`save_last` keeps the previous `last` as `prev`; `resume_candidates` lists a folder's
checkpoints newest first and `restore_newest` restores the first intact one, with a warning
for each one skipped.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from pmcore.config import config_to_dict
from pmcore.errors import UserError, first_nonfinite
from pmcore.llm_weights import file_sha256

__all__ = ["CheckpointError", "CheckpointMisfit", "FORMAT", "save_checkpoint", "restore_checkpoint", "BestK",
           "model_state", "copy_checkpoint", "save_last", "resume_candidates",
           "restore_newest"]

FORMAT = "pmtorch-ckpt-v1"


class CheckpointError(UserError, ValueError):
    """A checkpoint that does not fit the model or the format."""


class CheckpointMisfit(CheckpointError):
    """An intact checkpoint of another model (keys, shapes, LLM weights): restore_newest tries
    no other one."""


def _paths(path) -> tuple[Path, Path]:
    """(json, safetensors) of a checkpoint named by `path`, with or without either suffix."""
    s = str(path)
    for suf in (".json", ".safetensors"):
        if s.endswith(suf):
            s = s[: -len(suf)]
    return Path(s + ".json"), Path(s + ".safetensors")


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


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
    stmp = spath.with_name(spath.name + ".partial")
    save_file(tensors, str(stmp))
    _fsync(stmp)
    side["safetensors_sha256"] = file_sha256(stmp)
    stmp.replace(spath)
    jtmp = jpath.with_name(jpath.name + ".partial")
    with open(jtmp, "w") as f:
        f.write(json.dumps(side, indent=1, sort_keys=True))
        f.flush()
        os.fsync(f.fileno())
    jtmp.replace(jpath)
    return jpath


def save_last(directory: str | Path, model, optimizer=None, meta: dict | None = None) -> Path:
    """Saves `<directory>/last`, keeping the previous one as `<directory>/prev` (unless it
    is of the same step, e.g. a step checkpoint that is also the epoch end: then it is
    replaced and `prev` stays an older step)."""
    d = Path(directory)
    try:
        same = _read_side(d / "last.json").get("step") == (meta or {}).get("step")
    except (CheckpointError, OSError):
        same = False
    if not same:
        for a, b in zip(_paths(d / "last"), _paths(d / "prev")):
            if a.exists():
                os.replace(a, b)
    return save_checkpoint(d / "last", model, optimizer, meta)


def _read_side(jpath: Path) -> dict:
    try:
        side = json.loads(jpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{jpath}: not valid JSON, the sidecar is damaged ({e})") from None
    if not isinstance(side, dict):
        raise CheckpointError(f"{jpath}: not a pmtorch checkpoint sidecar")
    return side


def resume_candidates(directory: str | Path) -> list[Path]:
    """The checkpoints of a folder (their names without suffix), newest step first (`last`
    before the others at the same step); a sidecar that cannot be read sorts as step -1."""
    d = Path(directory)
    found = []
    for j in d.glob("*.json"):
        if j.name == "best.json":
            continue
        try:
            side = _read_side(j)
            step = int(side.get("step", -1)) if side.get("format") == FORMAT else None
        except (CheckpointError, OSError, ValueError, TypeError):
            step = -1
        if step is None:
            continue
        found.append((-step, j.stem != "last", j.stem != "prev", j.stem, d / j.stem))
    for s in d.glob("*.safetensors"):  # a checkpoint whose sidecar is lost
        if not s.with_suffix(".json").exists():
            found.append((1, True, True, s.stem, d / s.stem))
    return [p for *_, p in sorted(found)]


def restore_newest(candidates, model, optimizer=None, restore_rng: bool = True, warn=None
                   ) -> tuple[Path, dict]:
    """(path, sidecar) of the first of `candidates` that restores; each damaged one skipped is
    reported through `warn` (default: one line on stderr). A CheckpointMisfit (another model)
    is raised at once; the first one's error when none restores."""
    warn = warn or (lambda text: print(f"pmtorch: warning: {text}", file=sys.stderr))
    candidates = list(candidates)
    if not candidates:
        raise CheckpointError("no checkpoint to restore")
    first = None
    for n, path in enumerate(candidates):
        try:
            return path, restore_checkpoint(path, model, optimizer, restore_rng)
        except CheckpointMisfit:
            raise
        except CheckpointError as e:
            first = first or e
            nxt = candidates[n + 1] if n + 1 < len(candidates) else None
            warn(f"{e}; " + (f"trying {nxt}" if nxt else "no other checkpoint to try"))
    raise first


def restore_checkpoint(path: str | Path, model, optimizer=None, restore_rng: bool = True) -> dict:
    """Loads a checkpoint into `model` (and `optimizer`); returns the sidecar dict."""
    jpath, spath = _paths(path)
    for p in (jpath, spath):
        if not p.is_file():
            raise CheckpointError(f"checkpoint file {p} does not exist")
    side = _read_side(jpath)
    if side.get("format") != FORMAT:
        raise CheckpointError(f"{jpath}: format {side.get('format')!r}, expected {FORMAT!r}")
    m = _unwrap(model)
    if side.get("llm_sha256", "") != m.llm_sha256:
        raise CheckpointMisfit(
            f"{jpath}: trained with LLM weights {side.get('llm_sha256')!r}, the model has "
            f"{m.llm_sha256!r} (pass the same --set llm.weights=FILE)")
    want_sha = side.get("safetensors_sha256")
    if want_sha is not None and file_sha256(spath) != want_sha:
        raise CheckpointError(f"{spath}: damaged (its sha256 is not the one {jpath.name} "
                              "recorded at save)")
    try:
        tensors = load_file(str(spath))
    except Exception as e:  # safetensors raises its own error types on a damaged file
        raise CheckpointError(f"{spath}: cannot read it ({type(e).__name__}: {e})") from None
    bad = first_nonfinite((k, v.float().numpy()) for k, v in tensors.items()
                          if v.is_floating_point())
    if bad is not None:
        raise CheckpointError(f"{spath}: tensor {bad[0]} is not finite ({bad[1]}); refusing "
                              "to restore it")
    ms = {k[6:]: v for k, v in tensors.items() if k.startswith("model/")}
    want = model_state(m)
    missing, extra = sorted(set(want) - set(ms)), sorted(set(ms) - set(want))
    if missing or extra:
        raise CheckpointMisfit(f"{spath}: in model but not in checkpoint {missing}; in "
                              f"checkpoint but not in model {extra}")
    for k, v in want.items():
        if tuple(v.shape) != tuple(ms[k].shape):
            raise CheckpointMisfit(f"{spath}: {k} has shape {tuple(ms[k].shape)}, model "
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
        if self.k <= 0 or not math.isfinite(float(value)):  # never a NaN "best"
            return False
        self.entries = [e for e in self.entries if e["name"] != name]  # a step evaluated again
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
        tmp = self.index.with_name(self.index.name + ".partial")
        tmp.write_text(json.dumps(self.entries, indent=1))
        tmp.replace(self.index)
        return True

    @property
    def best(self) -> Path | None:
        return self.dir / self.entries[0]["name"] if self.entries else None


def copy_checkpoint(src: str | Path, dst: str | Path) -> None:
    for a, b in zip(_paths(src), _paths(dst)):
        shutil.copyfile(a, b)
