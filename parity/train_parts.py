"""The training half of `parity check`: clip loss, gradients, BatchNorm statistics, one step.

Both twins run the frames pmcore.trainspec.frames_trained names (the G frames with the
undetached memory for a stream model, the last frame alone without streams) in train mode
(BatchNorm batch statistics; dropout is already off), each with its own loss code
(`pmtorch.loss.clip_loss`, `pmjax.loss.clip_loss`). Gradients are mapped to torch keys with parity.naming and compared
relative to the gradient's norm (floored at GRAD_FLOOR x the global norm). The step is each
twin's own optimizer (clip, AdamW with weight-decay groups) at the epoch-0 learning rate.

In a float32 check the gradients behind a max-pool (parity.check.behind_max_pool) are judged
against `float64_gradients`, the same twins' gradients in float64: `grad/<key>` is the larger
of the two twins' float32 errors against pmtorch's float64 gradient (bounded by
check.MAX_POOL_BUDGET), `grad64/<key>` the float64 twins against each other.
"""

from __future__ import annotations

import numpy as np

from parity import naming

__all__ = ["loss_grads_step", "float64_gradients", "GRAD_FLOOR"]

GRAD_FLOOR = 1e-3


def _torch_part(t, arrays, cfg):
    import torch

    from pmtorch.loss import clip_loss

    t.train()
    t.zero_grad(set_to_none=True)
    device = next(t.parameters()).device      # the CPU, or --torch-device's
    loss, _ = clip_loss(t, {k: torch.from_numpy(np.ascontiguousarray(v)).to(device)
                               for k, v in arrays.items()}, cfg)
    loss.backward()
    grads = {k: (p.grad.detach().cpu().numpy().copy() if p.grad is not None
                 else np.zeros(p.shape, p.detach().cpu().numpy().dtype))
             for k, p in t.named_parameters() if p.requires_grad}
    return float(loss.detach()), grads


_VG = None


def _value_and_grad():
    """One jitted value_and_grad of pmjax.loss.clip_loss, shared by every check in the process.

    nnx.jit keys its cache on the model graph (structure and static attributes) and the batch
    shapes, so presets with the same tree (e.g. tiny and pangumotion at the CI width) and both
    directions reuse one XLA compile. pmjax.loss reads nothing from cfg (every setting comes from
    the model and the batch), so none is closed over here.
    """
    global _VG
    if _VG is None:
        from flax import nnx

        from pmjax.loss import clip_loss

        def f(model, batch):
            return clip_loss(model, batch, None, train=True)[0]

        @nnx.jit
        def vg(model, batch):
            return nnx.value_and_grad(f, argnums=nnx.DiffState(0, nnx.Param))(model, batch)
        _VG = vg
    return _VG


def _jax_part(j, arrays):
    """(loss, {path: grad Variable}, grads State): frames in train mode, memory carried."""
    import jax.numpy as jnp
    from flax import nnx

    loss, grads = _value_and_grad()(j, {k: jnp.asarray(v) for k, v in arrays.items()})
    flat = {tuple(p): v for p, v in nnx.to_flat_state(grads)}
    return float(loss), flat, grads


def _grads_by_torch_key(table, flat):
    out = {}
    for key, e in table.items():
        if e.kind == "param" and e.path in flat:
            out[key] = naming._backward(np.asarray(flat[e.path].get_value()), e.transform)
    return out


def _optimizer_update(opt, model, grads, cfg) -> None:
    """`opt.update(model, grads)` as one jitted program, shared through pmjax.programs (key
    "optimizer_update", the model graph and cfg). Run eagerly, optax's clip and AdamW dispatch
    one small XLA program per operation and parameter shape: 692 compiles and ~23 s on the first
    preset checked (2 CPUs), against one compile of the whole update (the optimizer step of
    pmjax's own train step is jitted the same way)."""
    import functools

    import jax
    from flax import nnx

    from pmjax.programs import PROGRAMS

    graph, state = nnx.split((opt, model))

    def build():
        def update(graph, state, grads):
            o, m = nnx.merge(graph, state)
            o.update(m, grads)
            return nnx.state((o, m))
        return jax.jit(functools.partial(update, graph))
    program = PROGRAMS.get(("optimizer_update", nnx.graphdef(model), cfg), build)
    nnx.update((opt, model), program(state, grads))


def _step_rows(t, j, grads_state, cfg, tols, compare, tol_for, Row):
    import torch
    from flax import nnx

    from pmjax import optim as jopt
    from pmtorch.optim import clip_gradients, make_optimizer

    # The jax optimizer gets pmtorch's gradients, so that this part tests the optimizers alone:
    # AdamW's first step is g / (|g| + eps) elementwise, which turns the rounding noise of a
    # near-zero gradient into a +-lr step (the gradients are compared above).
    import jax.numpy as jnp

    table = naming.key_table(t)
    by_path = {e.path: k for k, e in table.items() if e.kind == "param"}
    tg = {k: p.grad for k, p in t.named_parameters() if p.requires_grad}
    for path, var in nnx.to_flat_state(grads_state):
        key = by_path[tuple(path)]
        g = (tg[key].detach().cpu().numpy() if tg[key] is not None
             else np.zeros(var.get_value().shape, var.get_value().dtype))
        var.set_value(jnp.asarray(np.ascontiguousarray(naming._forward(g, table[key].transform))))
    opt = make_optimizer(t, cfg.train)  # epoch-0 learning rate
    clip_gradients(t.parameters(), cfg.train.grad_clip)
    opt.step()
    jo = jopt.make_optimizer(j, cfg, 1)  # clip -> AdamW, step 0 = epoch 0
    _optimizer_update(jo, j, grads_state, cfg)
    flat = {tuple(p): v for p, v in nnx.to_flat_state(nnx.state(j))}
    rows = []
    with torch.no_grad():
        for key, p in t.named_parameters():
            if not p.requires_grad:
                continue
            e = table[key]
            got = naming._backward(np.asarray(flat[e.path].get_value()), e.transform)
            n = f"step/{key}"
            rows.append(compare(n, p.detach().cpu().numpy(), got, tol_for(n, "step", tols)))
    return rows


def _arrays(batch) -> dict:
    return {k: v for k, v in batch.items()
            if isinstance(v, np.ndarray) and v.dtype.kind not in "USO"}


def _global_floor(grads: dict) -> float:
    total = float(np.sqrt(sum(float(np.sum(np.square(g, dtype=np.float64))) for g in grads.values())))
    return GRAD_FLOOR * total


def float64_gradients(t, j, batch, cfg) -> dict:
    """The train-mode clip gradients of float64 twins (parity.check.float64_pair; call within
    precision_scope("float64")): {"torch": {key: grad}, "jax": {key: grad}, "floor": GRAD_FLOOR
    x the global norm of pmtorch's}. Leaves t's gradients and both twins' BatchNorm statistics
    changed (use copies)."""
    arrays = _arrays(batch)
    _, t_grads = _torch_part(t, arrays, cfg)
    _, j_flat, _ = _jax_part(j, arrays)
    return {"torch": t_grads, "jax": _grads_by_torch_key(naming.key_table(t), j_flat),
            "floor": _global_floor(t_grads)}


def _floored(r, g, floor, tol):
    """A gradient that is zero in exact arithmetic (k_proj biases under softmax, biases ahead
    of a train-mode BatchNorm, the single pi logit bias) is rounding noise in both twins; its
    error is measured against GRAD_FLOOR x the global gradient norm instead of its own norm."""
    norm = float(np.linalg.norm(np.asarray(g, np.float64)))
    if norm < floor:
        r.max_rel = r.max_abs / floor if floor > 0 else r.max_abs
        r.ok = r.max_rel <= tol and r.note != "non-finite mismatch"
        r.note = f"~zero gradient (norm {norm:.1e}); relative to {GRAD_FLOOR:g} x global norm"
    return r


def _max_pool_rows(key, t32, j32, reference, tols, compare, tol_for) -> list:
    """grad/<key>: each twin's float32 gradient against pmtorch's float64 one, the worse of the
    two bounded by MAX_POOL_BUDGET; grad64/<key>: the float64 twins against each other."""
    from parity.check import FLOAT64_TOLS

    ref, ref_j, floor = reference["torch"][key], reference["jax"].get(key), reference["floor"]
    n = f"grad/{key}"
    budget = tol_for(n, "max_pool", tols)
    rt = _floored(compare(n, ref, t32, budget, metric="norm"), ref, floor, budget)
    rj = _floored(compare(n, ref, j32, budget, metric="norm"), ref, floor, budget)
    twins = _floored(compare(n, t32, j32, budget, metric="norm"), t32, floor, budget)
    r = rt if rt.max_rel >= rj.max_rel else rj
    r.ok = rt.ok and rj.ok
    r.parts = {"pmtorch": rt.max_rel, "pmjax": rj.max_rel, "twins": twins.max_rel}
    r.note = (f"max-pool rule: each twin vs float64 (pmtorch {rt.max_rel:.1e}, pmjax "
              f"{rj.max_rel:.1e}; twin vs twin {twins.max_rel:.1e})"
              + ("; ~zero gradient, relative to the floor" if "~zero" in rt.note else ""))
    n64 = f"grad64/{key}"
    if ref_j is None:
        return [r, compare(n64, ref, np.full(ref.shape, np.nan), 0.0)]
    r64 = compare(n64, ref, ref_j, tol_for(n64, "grad", tols, defaults=FLOAT64_TOLS),
                  metric="norm")
    return [r, _floored(r64, ref, floor, r64.tol)]


def loss_grads_step(t, j, batch, cfg, tols, compare, tol_for, Row, reference=None) -> list:
    """Rows: loss, grad/<key> for each trainable parameter, bn/<key> running statistics after
    the train-mode clip, step/<key> after one optimizer step. reference (float64_gradients):
    the max-pool rule for the parameters behind a max-pool (a float32 check)."""
    from parity.check import behind_max_pool

    arrays = _arrays(batch)
    t_loss, t_grads = _torch_part(t, arrays, cfg)
    j_loss, j_flat, grads_state = _jax_part(j, arrays)
    rows = [compare("loss", np.float64(t_loss), np.float64(j_loss), tol_for("loss", "loss", tols),
                    metric="rel")]
    table = naming.key_table(t)
    jg = _grads_by_torch_key(table, j_flat)
    floor = _global_floor(t_grads)
    for key, g in t_grads.items():
        n = f"grad/{key}"
        if key not in jg:
            rows.append(Row(n, g.shape, float("inf"), float("inf"), 0.0, False,
                            note="no pmjax gradient"))
            continue
        if reference is not None and behind_max_pool(key):
            rows += _max_pool_rows(key, g, jg[key], reference, tols, compare, tol_for)
            continue
        tol = tol_for(n, "grad", tols)
        rows.append(_floored(compare(n, g, jg[key], tol, metric="norm"), g, floor, tol))
    from flax import nnx

    flat = {tuple(p): v for p, v in nnx.to_flat_state(nnx.state(j))}
    sd = t.state_dict()
    for key, e in table.items():
        if e.kind == "buffer" and e.path is not None:
            n = f"bn/{key}"
            rows.append(compare(n, sd[key].cpu().numpy(), np.asarray(flat[e.path].get_value()),
                                tol_for(n, "bn", tols), metric="rel"))
    return rows + _step_rows(t, j, grads_state, cfg, tols, compare, tol_for, Row)
