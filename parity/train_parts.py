"""The training half of `parity check`: clip loss, gradients, BatchNorm statistics, one step.

Both twins run the G frames in train mode (BatchNorm batch statistics; dropout is already off)
with the undetached memory, each with its own loss code (`pmtorch.loss.clip_loss`,
`pmjax.loss.frame_loss` summed over the same frames). Gradients are mapped to torch keys with
parity.naming and compared relative to the gradient's norm. The step is each twin's own
optimizer (AdamW, weight-decay groups, gradient clipping) at the epoch-0 learning rate.
Parts whose pmjax module does not exist yet come out as rows marked "skipped".
"""

from __future__ import annotations

import importlib

import numpy as np

from parity import naming

__all__ = ["loss_grads_step"]


def _skip(Row, name: str, why: str):
    return Row(name, (), 0.0, 0.0, 0.0, True, note=f"skipped: {why}")


def _module(name: str):
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError:
        return None


def _torch_part(t, arrays, cfg):
    import torch

    from pmtorch.loss import clip_loss

    t.train()
    t.zero_grad(set_to_none=True)
    loss, _, _ = clip_loss(t, {k: torch.from_numpy(np.ascontiguousarray(v))
                               for k, v in arrays.items()}, cfg)
    loss.backward()
    grads = {k: (p.grad.detach().numpy().copy() if p.grad is not None else np.zeros(p.shape, np.float32))
             for k, p in t.named_parameters() if p.requires_grad}
    return float(loss.detach()), grads


def _jax_loss_fn(jloss, arrays, cfg):
    import jax.numpy as jnp

    frames_rule = getattr(jloss, "frames_trained", None)
    if frames_rule is None:
        from pmtorch.loss import frames_trained as frames_rule
    frames = frames_rule(cfg)
    G = cfg.data.num_frames
    run = range(G) if len(frames) > 1 else frames

    def f(model):
        memory, total = None, 0.0
        for g in run:
            fr = {k: jnp.asarray(v[g]) for k, v in arrays.items()}
            out, memory = model(fr, memory, train=True)
            loss, _ = jloss.frame_loss(out, fr, cfg)
            total = total + loss
        return total
    return f


def _jax_part(j, arrays, cfg, jloss):
    from flax import nnx

    f = _jax_loss_fn(jloss, arrays, cfg)
    loss, grads = nnx.value_and_grad(f, argnums=nnx.DiffState(0, nnx.Param))(j)
    flat = {tuple(p): v for p, v in nnx.to_flat_state(grads)}
    return float(loss), flat, grads


def _grads_by_torch_key(table, flat):
    out = {}
    for key, e in table.items():
        if e.kind == "param" and e.path in flat:
            out[key] = naming._backward(np.asarray(flat[e.path].get_value()), e.transform)
    return out


def _step_rows(t, j, grads_state, cfg, tols, compare, tol_for, Row):
    import torch

    jopt = _module("pmjax.optim")
    if jopt is None:
        return [_skip(Row, "step/*", "pmjax.optim not written yet")]
    from pmtorch.optim import clip_gradients, make_optimizer

    opt = make_optimizer(t, cfg.train)
    clip_gradients(t.parameters(), cfg.train.grad_clip)
    opt.step()
    try:
        jopt.parity_step(j, grads_state, cfg.train)  # the twin's own: clip + AdamW at epoch 0
    except AttributeError:
        return [_skip(Row, "step/*", "pmjax.optim has no parity_step(model, grads, train_cfg)")]
    table = naming.key_table(t)
    from flax import nnx

    flat = {tuple(p): v for p, v in nnx.to_flat_state(nnx.state(j))}
    rows = []
    with torch.no_grad():
        for key, p in t.named_parameters():
            if not p.requires_grad:
                continue
            e = table[key]
            got = naming._backward(np.asarray(flat[e.path].get_value()), e.transform)
            n = f"step/{key}"
            rows.append(compare(n, p.detach().numpy(), got, tol_for(n, "step", tols)))
    return rows


def loss_grads_step(t, j, batch, cfg, tols, compare, tol_for, Row) -> list:
    """Rows: loss, grad/<key> for each trainable parameter, bn/<key> running statistics after
    the train-mode clip, step/<key> after one optimizer step."""
    arrays = {k: v for k, v in batch.items()
              if isinstance(v, np.ndarray) and v.dtype.kind not in "USO"}
    jloss = _module("pmjax.loss")
    if jloss is None:
        return [_skip(Row, "loss", "pmjax.loss not written yet")]
    t_loss, t_grads = _torch_part(t, arrays, cfg)
    j_loss, j_flat, grads_state = _jax_part(j, arrays, cfg, jloss)
    rows = [compare("loss", np.float64(t_loss), np.float64(j_loss), tol_for("loss", "loss", tols))]
    table = naming.key_table(t)
    jg = _grads_by_torch_key(table, j_flat)
    for key, g in t_grads.items():
        n = f"grad/{key}"
        if key not in jg:
            rows.append(Row(n, g.shape, float("inf"), float("inf"), 0.0, False,
                            note="no pmjax gradient"))
            continue
        rows.append(compare(n, g, jg[key], tol_for(n, "grad", tols), metric="norm"))
    from flax import nnx

    flat = {tuple(p): v for p, v in nnx.to_flat_state(nnx.state(j))}
    sd = t.state_dict()
    for key, e in table.items():
        if e.kind == "buffer" and e.path is not None:
            n = f"bn/{key}"
            rows.append(compare(n, sd[key].numpy(), np.asarray(flat[e.path].get_value()),
                                tol_for(n, "tap", tols)))
    return rows + _step_rows(t, j, grads_state, cfg, tols, compare, tol_for, Row)
