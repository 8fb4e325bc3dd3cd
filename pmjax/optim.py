"""AdamW with the upstream weight-decay groups, clip (UPSTREAM_SPEC D.3); the per-epoch
warmup-cosine schedule is pmcore.trainspec.lr_at_epoch, traced here on the step count.

Decay applies to Linear and Conv kernels only (leaf name `kernel`); biases, LayerNorm /
BatchNorm scales, the type embeddings and everything else get none. Frozen arrays are not
nnx.Param, so `nnx.Optimizer(model, tx, wrt=nnx.Param)` holds no state for them.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from pmcore.config import Config
from pmcore.trainspec import lr_at_epoch

__all__ = ["decay_mask", "decay_group_sizes",
           "clip_by_global_norm_torch", "make_tx", "make_optimizer"]


def _is_decayed(path) -> bool:
    return str(path[-1]) == "kernel"


def decay_mask(params):
    """Pytree of bools with the structure of `params` (an nnx.State of Params): True = decay."""
    def names(path):  # state keys only (drops the Variable's trailing `.value` attribute)
        return [p.key if hasattr(p, "key") else p.idx for p in path
                if hasattr(p, "key") or hasattr(p, "idx")]

    return jax.tree_util.tree_map_with_path(lambda path, _: _is_decayed(names(path)), params)


def decay_group_sizes(model: nnx.Module) -> tuple[int, int]:
    """(parameters with weight decay, parameters without) over the model's nnx.Params."""
    decay = no_decay = 0
    for path, var in nnx.to_flat_state(nnx.state(model, nnx.Param)):
        n = math.prod(var.get_value().shape)
        if _is_decayed(path):
            decay += n
        else:
            no_decay += n
    return decay, no_decay


def clip_by_global_norm_torch(max_norm: float) -> optax.GradientTransformation:
    """torch.nn.utils.clip_grad_norm_: g * min(1, max_norm / (||g|| + 1e-6))."""
    def init(params):
        return optax.EmptyState()

    def update(updates, state, params=None):
        norm = optax.global_norm(updates)
        coef = jnp.minimum(1.0, max_norm / (norm + 1e-6))
        return jax.tree.map(lambda g: g * coef.astype(g.dtype), updates), state

    return optax.GradientTransformation(init, update)


def make_tx(cfg: Config, steps_per_epoch: int) -> optax.GradientTransformation:
    """clip(grad_clip) -> AdamW(lr of epoch = step // steps_per_epoch, masked decay). A new
    transformation per call (equal values, other function objects); the jitted train step is
    shared by key, pmjax.programs."""
    t = cfg.train
    spe = max(int(steps_per_epoch), 1)

    def schedule(count):
        return lr_at_epoch(t, count // spe, xp=jnp)

    return optax.chain(
        clip_by_global_norm_torch(t.grad_clip),
        optax.adamw(schedule, b1=t.betas[0], b2=t.betas[1], eps=t.eps,
                    weight_decay=t.weight_decay, mask=decay_mask))


def make_optimizer(model: nnx.Module, cfg: Config, steps_per_epoch: int) -> nnx.Optimizer:
    return nnx.Optimizer(model, make_tx(cfg, steps_per_epoch), wrt=nnx.Param)
