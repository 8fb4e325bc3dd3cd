"""Whole-model conversion between the twins (through parity.naming), and trained checkpoints.

`jax_skeleton(cfg)` is an abstract pmjax PanguMotion (shapes only, no initialisation cost):
the converters assign every leaf, so nothing of an initialised model would survive anyway.
"""

from __future__ import annotations

from parity import naming

__all__ = ["jax_skeleton", "torch_to_jax_model", "jax_to_torch_model", "torch_skeleton"]


def jax_skeleton(cfg):
    """pmjax PanguMotion(cfg) with abstract leaves (jax.ShapeDtypeStruct)."""
    from flax import nnx

    from pmjax.model import PanguMotion

    return nnx.eval_shape(lambda: PanguMotion(cfg, rngs=nnx.Rngs(0)))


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
    """Writes torch_model's values as a pmjax checkpoint at `dst` (pmjax.checkpoint)."""
    ck = _jax_checkpoint()
    j, _ = torch_to_jax_model(torch_model)
    return ck.save_checkpoint(dst, j, None, meta=meta)


def torch_ckpt_to_jax(src, dst):
    """`parity convert torch2jax SRC DST`: see save_jax_checkpoint."""
    _jax_checkpoint()
    raise NotImplementedError("torch2jax checkpoint conversion awaits pmjax.checkpoint")


def jax_ckpt_to_torch(src, dst):
    """`parity convert jax2torch SRC DST`."""
    _jax_checkpoint()
    raise NotImplementedError("jax2torch checkpoint conversion awaits pmjax.checkpoint")
