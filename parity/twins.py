"""Whole-model conversion between the twins (through parity.naming), and trained checkpoints.

`jax_skeleton(cfg)` is an abstract pmjax PanguMotion (shapes only, no initialisation cost):
the converters assign every leaf, so nothing of an initialised model would survive anyway.
"""

from __future__ import annotations

from pathlib import Path

from parity import naming

__all__ = ["jax_skeleton", "abstract_like", "torch_to_jax_model", "jax_to_torch_model",
           "torch_skeleton"]


def jax_skeleton(cfg):
    """pmjax PanguMotion(cfg) with abstract leaves (jax.ShapeDtypeStruct)."""
    from flax import nnx

    from pmjax.model import PanguMotion

    return nnx.eval_shape(lambda: PanguMotion(cfg, rngs=nnx.Rngs(0)))


def abstract_like(jax_model):
    """A copy of pmjax `jax_model` with every leaf abstract (jax.ShapeDtypeStruct): the same
    tree as jax_skeleton(cfg) of its config, without tracing the constructor again (several
    seconds per model on CPU)."""
    import jax
    from flax import nnx

    graphdef, state = nnx.split(jax_model)
    return nnx.merge(graphdef, jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state))


def torch_skeleton(cfg):
    """pmtorch PanguMotion(cfg), default-initialised (cheap), to receive converted values."""
    from pmtorch.model import PanguMotion

    return PanguMotion(cfg)


def torch_to_jax_model(torch_model, state_dict: dict | None = None):
    """(pmjax model, torch-only buffers) holding torch_model's (or `state_dict`'s) values."""
    j = jax_skeleton(torch_model.cfg)
    only = naming.torch_to_jax(torch_model, j, state_dict)
    j.llm_identity = getattr(torch_model, "llm_sha256", "")
    return j, only


def jax_to_torch_model(jax_model, cfg, torch_only: dict | None = None):
    """A pmtorch model holding jax_model's values (BatchNorm counters from `torch_only`)."""
    t = torch_skeleton(cfg)
    naming.jax_to_torch(jax_model, t, torch_only)
    t.llm_sha256 = getattr(jax_model, "llm_identity", "")
    return t


def _jax_checkpoint():
    try:
        from pmjax import checkpoint
    except ModuleNotFoundError:
        raise ValueError("pmjax/checkpoint.py is not written yet: torch <-> jax checkpoint "
                         "conversion needs its save/restore functions") from None
    return checkpoint


def save_jax_checkpoint(torch_model, dst, meta: dict):
    """Writes torch_model's values as a pmjax checkpoint directory `dst` (fresh optimizer)."""
    import tempfile

    from pmtorch.checkpoint import save_checkpoint

    with tempfile.TemporaryDirectory() as tmp:
        save_checkpoint(Path(tmp) / "ck", torch_model, None, meta=meta)
        return torch_ckpt_to_jax(Path(tmp) / "ck", dst)


def torch_ckpt_to_jax(src, dst):
    """`parity convert torch2jax SRC DST` (parity.ckpt)."""
    _jax_checkpoint()
    from parity.ckpt import torch_ckpt_to_jax as f

    return f(src, dst)


def jax_ckpt_to_torch(src, dst):
    """`parity convert jax2torch SRC DST` (parity.ckpt)."""
    _jax_checkpoint()
    from parity.ckpt import jax_ckpt_to_torch as f

    return f(src, dst)
