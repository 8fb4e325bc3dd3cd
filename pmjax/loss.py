"""Losses (UPSTREAM_SPEC D.1, D.2), pure functions of (outputs, frame).

Shape letters: B batch, N agents, K modes, F future steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from pmcore.contract import frame as frame_of
from pmcore.contract import model_arrays
from pmcore.trainspec import LOSS_PARTS, frames_trained, streams_on
from pmjax.prng import split_key_array

__all__ = ["smooth_l1", "best_mode", "frame_loss", "has_streams", "clip_loss"]


def smooth_l1(pred, target, beta: float = 1.0):
    """Elementwise SmoothL1 (torch, beta 1): 0.5 d^2 / beta if |d| < beta else |d| - beta / 2."""
    d = jnp.abs(pred - target)
    return jnp.where(d < beta, 0.5 * d * d / beta, d - 0.5 * beta)


def best_mode(y_hat, y):
    """argmin_k sum_t ||y_hat_k,t - y_t||_2 (ADE-based). y_hat (B, K, F, 2), y (B, F, 2) -> (B,)."""
    return jnp.argmin(jnp.linalg.norm(y_hat - y[:, None], axis=-1).sum(-1), axis=-1)


def frame_loss(outputs: dict, frame: dict, cfg=None):
    """reg + cls + others for one sub-scene (all weights 1). Returns (loss, parts).

    reg: SmoothL1 of the focal agent's best mode, mean over B*F*2; cls: cross-entropy of pi
    against the best mode; others: SmoothL1 over the valid target steps of agents 1..N-1 (mean
    over the selected elements; 0 when none is valid).
    """
    y = frame["target"][:, 0]                                               # (B, F, 2)
    y_hat, pi = outputs["y_hat"], outputs["pi"]
    best = best_mode(y_hat, y)
    pick = jax.nn.one_hot(best, y_hat.shape[1], dtype=y_hat.dtype)               # (B, K)
    y_best = jnp.einsum("bkfc,bk->bfc", y_hat, pick)                               # (B, F, 2)
    reg = smooth_l1(y_best, y).mean()
    cls = optax.softmax_cross_entropy_with_integer_labels(pi, best).mean()
    mask = frame["target_valid"][:, 1:]                                     # (B, N-1, F)
    err = smooth_l1(outputs["y_hat_others"], frame["target"][:, 1:])       # (B, N-1, F, 2)
    count = 2.0 * mask.sum()
    others = jnp.where(mask[..., None], err, 0.0).sum() / jnp.maximum(count, 1.0)
    loss = reg + cls + others
    return loss, dict(zip(LOSS_PARTS, (reg, cls, others)))


def has_streams(model) -> bool:
    """Whether the model has a scene or a trajectory stream (pmcore.trainspec frames rule)."""
    return streams_on(getattr(model, "scene_interact", None) is not None,
                      getattr(model, "traj_interact", None) is not None)


def clip_loss(model, batch: dict, cfg=None, train: bool = True, key=None, scan: bool | None = None,
              trim_last: bool | None = None):
    """The clip loss of a (G, B, ...) batch (pmcore.trainspec): a stream model runs the G
    frames in order with the memory carried (not detached, D.2) and sums their losses; a
    model without streams runs and trains the last frame only (upstream BaseLightningModule).

    Returns (loss, aux): aux = {"parts": {part: sum over the trained frames}, "frames": [one
    {"loss", *LOSS_PARTS} per trained frame], "outputs": the last frame's outputs, "memory":
    the last memory} (pmtorch's clip_loss returns the same, without "memory").
    trim_last (default: the model has an LLM block): the last frame runs with
    need_memory=False, as in pmtorch: its memory is never used, so the frozen block's last
    layer computes only the agent tokens (the same loss; aux["memory"] is then None).
    scan (default: at least two frames between the first and the trimmed last): those frames
    run as one `lax.scan` body (the same computation; XLA compiles one copy of the
    with-memory frame instead of one per frame, forward and backward). BatchNorm running
    statistics are threaded through the scan and written back to `model`.
    """
    G = batch["x_valid"].shape[0]
    seeds = split_key_array(key, G)                       # (G, 2): stackable for the scan
    keys = [None] * G if seeds is None else [seeds[g] for g in range(G)]
    if not has_streams(model):
        (g,) = frames_trained(G, False)
        f = frame_of(batch, g)
        outputs, memory = model(f, None, train=train, key=keys[g],
                                need_memory=not (trim_last is None or trim_last))
        loss, p = frame_loss(outputs, f, cfg)
        return loss, {"parts": dict(p), "frames": [{"loss": loss, **p}],
                      "outputs": outputs, "memory": memory}
    if trim_last is None:
        trim_last = getattr(model, "llm", None) is not None
    end = G - 1 if trim_last and G > 1 else G             # frames 1..end-1 run in the middle
    if scan is None:
        scan = end - 1 >= 2
    f = frame_of(batch, 0)
    outputs, memory = model(f, None, train=train, key=keys[0],
                            need_memory=not (trim_last and G == 1))
    total, p = frame_loss(outputs, f, cfg)
    frames, parts = [{"loss": total, **p}], dict(p)

    def add(loss, p):
        nonlocal total, parts
        total = total + loss
        frames.append({"loss": loss, **p})
        parts = {k: parts[k] + p[k] for k in parts}

    if end - 1 >= 1 and not scan:
        for g in range(1, end):
            f = frame_of(batch, g)
            outputs, memory = model(f, memory, train=train, key=keys[g])
            add(*frame_loss(outputs, f, cfg))
    elif end - 1 >= 1:
        graphdef, stats, rest = nnx.split(model, nnx.BatchStat, ...)

        def body(carry, xs):
            stats, memory = carry
            f, k = xs
            m = nnx.merge(graphdef, stats, rest)
            out, memory = m(f, memory, train=train, key=k)
            loss, p = frame_loss(out, f, cfg)
            return (nnx.state(m, nnx.BatchStat), memory), (loss, p, out)

        xs = ({name: v[1:end] for name, v in model_arrays(batch).items()},
              None if seeds is None else seeds[1:end])
        (stats, memory), (losses, p, outs) = jax.lax.scan(body, (stats, memory), xs)
        nnx.update(model, stats)
        total = total + losses.sum()
        frames += [{"loss": losses[i], **{k: p[k][i] for k in p}} for i in range(end - 1)]
        parts = {k: parts[k] + p[k].sum() for k in parts}
        outputs = jax.tree.map(lambda v: v[-1], outs)
    if end < G:
        f = frame_of(batch, G - 1)
        outputs, memory = model(f, memory, train=train, key=keys[G - 1], need_memory=False)
        add(*frame_loss(outputs, f, cfg))
    return total, {"parts": parts, "frames": frames, "outputs": outputs, "memory": memory}
