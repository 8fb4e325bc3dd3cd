"""Whole-model conversion between the twins (through parity.naming); parity.ckpt builds the
checkpoint converters on it.

`jax_skeleton(cfg)` is an abstract pmjax PanguMotion (shapes only, no initialisation cost):
the converters assign every leaf, so nothing of an initialised model would survive anyway.
"""

from __future__ import annotations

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
