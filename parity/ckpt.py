"""Trained checkpoints between the twins: pmtorch (safetensors + JSON sidecar) <-> pmjax (orbax).

Model values go through parity.naming. AdamW state maps per parameter: torch `exp_avg`,
`exp_avg_sq`, `step` <-> optax `mu`, `nu` (same layout transform as the parameter) and the
optimizer counts. Config, step, epoch and batch position are kept. What only pmtorch has (the
sidecar's optimizer groups, BatchNorm `num_batches_tracked`, the torch RNG state) travels in the
pmjax meta under "pmtorch", so that torch -> jax -> torch is bit-exact. The frozen LLM block is
in neither checkpoint; both record its identity (sha256), which is carried over.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from parity import naming, twins

__all__ = ["torch_ckpt_to_jax", "jax_ckpt_to_torch", "save_jax_checkpoint"]


def _param_names(t, cfg):
    from pmtorch.optim import param_groups

    return [n for g in param_groups(t, cfg.train.weight_decay) for n in g["names"]]


def _opt_paths(opt_flat):
    """Optimizer flat state -> ({(moment, model path): path}, [count paths])."""
    moments, counts = {}, []
    for path in opt_flat:
        for m in ("mu", "nu"):
            if m in path:
                i = path.index(m)
                moments[(m, tuple(path[i + 1:]))] = path
                break
        else:
            counts.append(path)
    return moments, counts


def _torch_model(cfg, llm_sha):
    from pmtorch.model import PanguMotion
    from pmtorch.optim import make_optimizer

    t = PanguMotion(cfg)
    t.llm_sha256 = llm_sha
    return t, make_optimizer(t, cfg.train)


def torch_ckpt_to_jax(src, dst) -> Path:
    """`parity convert torch2jax SRC DST`: SRC a pmtorch checkpoint path (no suffix or either
    suffix), DST a pmjax checkpoint directory."""
    import jax.numpy as jnp
    from flax import nnx
    from safetensors.torch import load_file

    from pmcore.config import config_from_dict
    from pmjax.checkpoint import Checkpointer
    from pmjax.train import Trainer
    from pmtorch.checkpoint import _paths, restore_checkpoint

    jpath, spath = _paths(src)
    side = json.loads(Path(jpath).read_text())
    cfg = config_from_dict(side["config"], where=str(jpath))
    t, opt = _torch_model(cfg, side.get("llm_sha256", ""))
    restore_checkpoint(src, t, opt, restore_rng=False)
    j, torch_only = twins.torch_to_jax_model(t)
    j.llm_identity = t.llm_sha256
    trainer = Trainer(j, cfg, steps_per_epoch=1)
    flat = {tuple(p): v for p, v in nnx.to_flat_state(trainer.state)}
    opt_flat = {p[1:]: v for p, v in flat.items() if p[0] == 1}
    moments, counts = _opt_paths(opt_flat)
    table = naming.key_table(t)
    tstate = opt.state_dict()["state"]
    names = _param_names(t, cfg)
    steps = set()
    for i, name in enumerate(names):
        e = table[name]
        st = tstate.get(i)
        for m, tk in (("mu", "exp_avg"), ("nu", "exp_avg_sq")):
            var = opt_flat[moments[(m, e.path)]]
            cur = var.get_value()
            # no torch state yet (a fresh optimizer): zeros already in the jax layout
            a = (np.ascontiguousarray(naming._forward(st[tk].numpy(), e.transform))
                 if st is not None else np.zeros(cur.shape, cur.dtype))
            if a.shape != tuple(cur.shape) or a.dtype != cur.dtype:
                raise naming.NamingError(f"{spath}: optimizer {tk} of {name} -> {m}{e.path}: "
                                         f"expected {tuple(cur.shape)} {cur.dtype}, got "
                                         f"{a.shape} {a.dtype}")
            var.set_value(jnp.asarray(a))
        steps.add(int(st["step"]) if st is not None else 0)
    if len(steps) > 1:
        raise naming.NamingError(f"{spath}: parameters have different AdamW steps {sorted(steps)}")
    step = steps.pop() if steps else 0
    for p in counts:
        v = opt_flat[p]
        v.set_value(jnp.asarray(step, v.get_value().dtype))
    tensors = load_file(str(spath))
    keep = {k: v for k, v in side.items() if k != "config"}
    extra = {"pmtorch": {"sidecar": keep,
                         "torch_only": {k: int(np.asarray(v)) for k, v in torch_only.items()},
                         "rng": tensors["rng/torch"].tolist() if "rng/torch" in tensors else None}}
    ck = Checkpointer(dst)
    ck.save(trainer, int(side.get("epoch", 0)), int(side.get("batch_in_epoch", 0)), extra=extra)
    ck.close()
    return Path(dst)


def jax_ckpt_to_torch(src, dst) -> Path:
    """`parity convert jax2torch SRC DST`: SRC a pmjax checkpoint directory (latest step of
    last/), DST a pmtorch checkpoint path."""
    import torch
    from flax import nnx

    from pmcore.config import config_from_dict
    from pmjax.checkpoint import Checkpointer
    from pmjax.model import PanguMotion
    from pmjax.train import Trainer
    from pmtorch.checkpoint import save_checkpoint

    ck = Checkpointer(src)
    meta = ck.read_meta()
    cfg = config_from_dict(meta["config"], where=str(src))
    t, opt = _torch_model(cfg, meta.get("llm_identity", ""))
    # a concrete pmjax model of the right tree (cheaper than tracing a skeleton): the restore
    # overwrites all but the frozen block, which neither checkpoint holds
    j = PanguMotion(cfg, rngs=nnx.Rngs(0))
    j.llm_identity = meta.get("llm_identity", "")
    trainer = Trainer(j, cfg, steps_per_epoch=1)
    ck.restore(trainer)
    ck.close()
    model, jopt = nnx.merge(trainer.graphdef, trainer.state)
    extra = meta.get("pmtorch", {})
    naming.jax_to_torch(model, t, extra.get("torch_only"))
    opt_flat = {tuple(p): v for p, v in nnx.to_flat_state(nnx.state(jopt))}
    moments, counts = _opt_paths(opt_flat)
    step = int(np.asarray(opt_flat[counts[0]].get_value())) if counts else 0
    table = naming.key_table(t)
    params = dict(t.named_parameters())
    state = {}
    for name in _param_names(t, cfg):
        e = table[name]
        if step == 0:
            continue
        st = {"step": torch.tensor(float(step))}
        for m, tk in (("mu", "exp_avg"), ("nu", "exp_avg_sq")):
            a = np.asarray(opt_flat[moments[(m, e.path)]].get_value())
            st[tk] = torch.from_numpy(np.ascontiguousarray(naming._backward(a, e.transform)).copy())
        state[params[name]] = st
    opt.state.update(state)
    side = dict(extra.get("sidecar", {}))
    groups = side.pop("optimizer_groups", None)
    if groups:
        for g, saved in zip(opt.param_groups, groups):
            g.update({k: (tuple(v) if k == "betas" else v) for k, v in saved.items()
                      if k != "params"})
    side.pop("format", None)
    side.pop("llm_sha256", None)
    for k in ("step", "epoch", "batch_in_epoch"):
        side.setdefault(k, meta.get(k, 0))
    with torch.random.fork_rng(devices=[]):  # save_checkpoint stores the global RNG state
        if extra.get("rng") is not None:
            torch.set_rng_state(torch.tensor(extra["rng"], dtype=torch.uint8))
        return Path(save_checkpoint(dst, t, opt, meta=side))


def save_jax_checkpoint(torch_model, dst, meta: dict) -> Path:
    """Writes torch_model's values as a pmjax checkpoint directory `dst` (fresh optimizer)."""
    import tempfile

    from pmtorch.checkpoint import save_checkpoint

    with tempfile.TemporaryDirectory() as tmp:
        save_checkpoint(Path(tmp) / "ck", torch_model, None, meta=meta)
        return torch_ckpt_to_jax(Path(tmp) / "ck", dst)
