"""`parity check`: both twins on the same three-frame batch, every tap compared (DESIGN.md Parity).

Numerics policy: dropout / drop-path off (rates set to 0), torch matmul precision "highest",
and one of two precisions (`--precision`, default float64):

    float64  both twins' parameters and buffers (`.double()`; every pmjax array cast, the
             frozen LLM block included) and the batch in float64, JAX under a scoped
             `jax.enable_x64` (other code in the process keeps float32). Every row twin
             against twin at FLOAT64_TOLS (1e-9): the twins agree to float64 rounding, so any
             difference in what they compute shows, and a float32 near-tie cannot flip.
    float32  every row twin against twin at DEFAULT_TOLS, except the gradients behind a
             max-pool (MAX_POOLED: the lane encoder max-pools over each lane's points, and a
             near-tie, value gap below ~1e-6, can pick different points in the two twins):
             these are judged against a float64 run of the same twins, `grad/<key>` each
             twin's float32 error against float64 within MAX_POOL_BUDGET (one budget for
             both), `grad64/<key>` the float64 twins against each other at 1e-9.

Parts, each a table row per compared array:

    frame{g}/{tap}       every named intermediate and output, eval mode, frames chained by memory
    frame{g}/memory.*    the memory handed to the next frame
    loss                 clip loss in train mode (BatchNorm batch statistics)
    grad/{torch key}     gradient of each trainable parameter, relative to its norm
    grad64/{torch key}   float32 only: the max-pool rule's float64 twins
    bn/{torch key}       BatchNorm running statistics after the train-mode clip
    step/{torch key}     each trainable parameter after one optimizer step

Tolerances (DESIGN.md "Tolerances"; measured errors in docs/parity/README.md):

    kind   float32 (DEFAULT_TOLS)                 float64 (FLOAT64_TOLS)
    tap    1e-5 max abs                            1e-9 relative to the array's magnitude
    loss   1e-6 relative                           1e-9 relative
    grad   1e-4 of the gradient's norm             1e-9 of the gradient's norm
    bn     1e-5 relative to their magnitude        1e-9 relative
    step   1e-6 max abs (both optimizers fed       1e-9 max abs
           pmtorch's gradients)
    max_pool  1e-2 of the norm, each twin vs float64 (float32 only)

(table suffix r: relative; n: norm-relative). `--tol pattern=value` overrides (fnmatch on the
row name; `max_pool=value` the budget). The first failing row in table order is named; exit
status 1 on any failure.
"""

from __future__ import annotations

import copy
import dataclasses
import fnmatch
import functools
import warnings
from pathlib import Path

import numpy as np

__all__ = ["Row", "DEFAULT_TOLS", "FLOAT64_TOLS", "PRECISIONS", "DEFAULT_PRECISION",
           "MAX_POOLED", "MAX_POOL_BUDGET", "behind_max_pool", "precision_scope",
           "float64_pair", "float64_batch", "parity_config", "build_pair", "forward_rows",
           "train_rows", "run_check", "format_table", "first_failure", "load_batch"]

from parity.precision import DEFAULT_PRECISION, PRECISIONS  # noqa: E402 (re-exported)
# Parameters whose gradient passes through a max over points (the lane encoder's two
# max-pools over each lane's P points): in float32 a near-tie (value gap below ~1e-6) can
# pick a different point in each twin, so these gradients are judged against a float64 run
# instead of twin against twin (docs/parity/README.md, "float32 and the max-pool rule").
MAX_POOLED = ("lane_embed.",)
MAX_POOL_BUDGET = 1e-2
DEFAULT_TOLS = {"tap": 1e-5, "loss": 1e-6, "bn": 1e-5, "grad": 1e-4, "step": 1e-6,
                "max_pool": MAX_POOL_BUDGET}
FLOAT64_TOLS = {"tap": 1e-9, "loss": 1e-9, "bn": 1e-9, "grad": 1e-9, "step": 1e-9}


def behind_max_pool(key: str) -> bool:
    """True for a pmtorch parameter key whose gradient passes through a max-pool."""
    return key.startswith(MAX_POOLED)


@dataclasses.dataclass
class Row:
    """One compared array. `err` is what `tol` bounds: max abs, or for gradients max abs over
    the gradient's L2 norm (`max_rel` column). `parts`: a max-pool rule row's errors
    (norm-relative) of each float32 twin against float64 and of the float32 twins against
    each other: {"pmtorch", "pmjax", "twins"}."""

    name: str
    shape: tuple
    max_abs: float
    max_rel: float
    tol: float
    ok: bool
    metric: str = "abs"
    note: str = ""
    parts: dict = dataclasses.field(default_factory=dict)


def _tol_for(name: str, kind: str, overrides: dict[str, float],
             defaults: dict[str, float] = DEFAULT_TOLS) -> float:
    for pat, v in overrides.items():
        if fnmatch.fnmatchcase(name, pat) or name.endswith("/" + pat) or name == pat:
            return v
    if kind == "max_pool" and "max_pool" in overrides:   # `--tol max_pool=value`: the budget
        return overrides["max_pool"]
    return defaults[kind]


def precision_scope(precision: str):
    """The JAX context a check of `precision` runs in: float64 turns on jax_enable_x64 for its
    duration only (`jax.enable_x64`, scoped: other code in the process keeps float32), float32
    turns it off (a process that enabled x64 still checks float32)."""
    import jax

    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return jax.enable_x64(precision == "float64")


def float64_batch(batch: dict) -> dict:
    """The batch with every floating array as float64 (float32 values are exact in float64)."""
    return {k: (v.astype(np.float64) if isinstance(v, np.ndarray) and v.dtype.kind == "f" else v)
            for k, v in batch.items()}


def float64_pair(t, j, copy_models: bool = False):
    """(pmtorch, pmjax) twins with every floating parameter and buffer in float64 (`.double()`;
    each pmjax array cast, the LLM block's Frozen arrays included). Call within
    precision_scope("float64"). copy_models: cast copies and leave t and j as they are."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    if not jax.config.jax_enable_x64:
        raise RuntimeError("float64_pair needs jax_enable_x64 (precision_scope('float64'))")
    t64 = (copy.deepcopy(t) if copy_models else t).double()
    graphdef, state = nnx.split(j)
    state = jax.tree.map(
        lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, state)
    if copy_models:
        return t64, nnx.merge(graphdef, state)
    nnx.update(j, state)
    return t64, j


def compare(name: str, ref, got, tol: float, metric: str = "abs") -> Row:
    """ref: the source twin's array, got: the converted twin's. metric "abs" bounds max |diff|;
    "rel" max |diff| / max |ref| (loss, BatchNorm statistics); "norm" max |diff| / ||ref||_2
    (gradients)."""
    a = np.asarray(ref, np.float64)
    b = np.asarray(got, np.float64)
    if a.shape != b.shape:
        return Row(name, tuple(a.shape), float("inf"), float("inf"), tol, False, metric,
                   f"shape {a.shape} vs {b.shape}")
    d = np.abs(a - b)
    if a.size == 0:
        return Row(name, a.shape, 0.0, 0.0, tol, True, metric)
    nonfinite = bool(np.any(~np.isfinite(a) ^ ~np.isfinite(b)))
    max_abs = float(np.nan_to_num(d, nan=0.0, posinf=0.0).max())
    if metric == "norm":
        scale = float(np.linalg.norm(a))
        max_rel = max_abs / scale if scale > 0 else (0.0 if max_abs == 0 else float("inf"))
        err = max_rel
    elif metric == "rel":  # relative to the array's largest magnitude
        scale = float(np.abs(a[np.isfinite(a)]).max()) if np.isfinite(a).any() else 0.0
        max_rel = max_abs / scale if scale > 0 else (0.0 if max_abs == 0 else float("inf"))
        err = max_rel
    else:
        scale = float(np.abs(a[np.isfinite(a)]).max()) if np.isfinite(a).any() else 0.0
        max_rel = max_abs / scale if scale > 0 else (0.0 if max_abs == 0 else float("inf"))
        err = max_abs
    ok = (err <= tol) and not nonfinite
    return Row(name, tuple(a.shape), max_abs, max_rel, tol, ok, metric,
               "non-finite mismatch" if nonfinite else "")


def parity_config(cfg):
    """cfg with dropout, attention dropout and drop-path off."""
    m = dataclasses.replace(cfg.model, dropout=0.0, attn_dropout=0.0, drop_path=0.0,
                            agent_drop_path=0.0)
    return dataclasses.replace(cfg, model=m)


def _llm_tensors(cfg, seed: int):
    from pmcore.llm_weights import load_llm_weights, random_llm_weights

    if not cfg.llm.enabled:
        return None
    if cfg.llm.weights and cfg.llm.weights != "random":
        return load_llm_weights(cfg.llm.weights, cfg.llm)
    return random_llm_weights(cfg.llm, seed)  # the twins' agreement does not depend on it


def build_pair(cfg, seed: int = 0, direction: str = "torch2jax", weights: str | Path | None = None):
    """(pmtorch model, pmjax model) with identical values, the source twin seeded."""
    from parity import twins

    tensors = _llm_tensors(cfg, seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if direction == "torch2jax":
            from pmtorch.model import build_model

            t = build_model(cfg, llm_tensors=tensors, seed=seed)
            if weights is not None:
                from pmtorch.checkpoint import restore_checkpoint

                restore_checkpoint(weights, t, restore_rng=False)
            j, _ = twins.torch_to_jax_model(t)
        elif direction == "jax2torch":
            if weights is not None:
                raise ValueError("--weights is a pmtorch checkpoint: use --direction torch2jax")
            from pmjax.model import build_model

            j = build_model(cfg, llm_tensors=tensors, seed=seed)
            t = twins.jax_to_torch_model(j, cfg)
        else:
            raise ValueError(f"direction must be torch2jax or jax2torch, got {direction!r}")
    # The identity string is a static attribute of the NNX graph, hence part of every jit cache
    # key: one value lets both directions and every preset of the same tree share one compile.
    j.llm_identity = "parity"
    return t, j


def load_batch(cfg, data: str | Path | None = None, synthetic: int | None = None, seed: int = 0):
    """A (G, B, ...) batch: the first samples of a preprocessed directory, or `synthetic`
    random samples in the contract layout (pmjax.testing.random_batch)."""
    if data is not None:
        from pmcore.batching import collate
        from pmcore.dataset import SceneDataset

        ds = SceneDataset(data, cfg.data)
        n = min(len(ds), synthetic or 2)
        if n == 0:
            raise ValueError(f"{data}: no scenarios")
        return collate([ds[i] for i in range(n)], cfg)
    from pmjax.testing import random_batch

    return random_batch(cfg, B=synthetic or 2, seed=seed)


def _numeric(batch: dict) -> dict:
    return {k: v for k, v in batch.items()
            if isinstance(v, np.ndarray) and v.dtype.kind not in "USO"}


def _np(x):
    if hasattr(x, "detach"):
        return x.detach().cpu().numpy()
    return np.asarray(x)


_JIT_FORWARD = None


def _jax_forward():
    """One jitted eval forward, shared by every check in the process (compile once per tree)."""
    global _JIT_FORWARD
    if _JIT_FORWARD is None:
        from flax import nnx

        @nnx.jit
        def fwd(model, frame, memory):
            return model(frame, memory, train=False, taps=True)
        _JIT_FORWARD = fwd
    return _JIT_FORWARD


def forward_rows(t, j, batch: dict, tols: dict[str, float],
                 defaults: dict[str, float] = DEFAULT_TOLS, metric: str = "abs") -> list[Row]:
    """Eval-mode forward of every frame with chained memory; taps, outputs and memory.
    metric: "abs" (float32: max abs) or "rel" (float64: relative to the array's magnitude)."""
    import jax.numpy as jnp
    import torch

    arrays = _numeric(batch)
    G = next(iter(arrays.values())).shape[0]
    rows, tmem, jmem = [], None, None
    t.eval()
    for g in range(G):
        fr = {k: v[g] for k, v in arrays.items()}
        with torch.no_grad():
            tout, tmem = t(fr, tmem, taps=True)
        jout, jmem = _jax_forward()(j, {k: jnp.asarray(v) for k, v in fr.items()}, jmem)
        tt, jt = dict(tout.pop("taps")), dict(jout.pop("taps"))
        names = list(tt) + [k for k in jt if k not in tt]
        for k in names:
            n = f"frame{g}/{k}"
            if k not in tt or k not in jt:
                rows.append(Row(n, (), float("inf"), float("inf"), 0.0, False,
                                note=f"tap only in {'pmjax' if k in jt else 'pmtorch'}"))
                continue
            rows.append(compare(n, _np(tt[k]), _np(jt[k]), _tol_for(n, "tap", tols, defaults),
                                metric))
        for k in tout:
            n = f"frame{g}/out.{k}"
            rows.append(compare(n, _np(tout[k]), _np(jout[k]), _tol_for(n, "tap", tols, defaults),
                                metric))
        for k in sorted(tmem):
            n = f"frame{g}/memory.{k}"
            rows.append(compare(n, _np(tmem[k]), _np(jmem[k]), _tol_for(n, "tap", tols, defaults),
                                metric))
    return rows


def train_rows(t, j, batch: dict, cfg, tols: dict[str, float],
               defaults: dict[str, float] = DEFAULT_TOLS, reference=None) -> list[Row]:
    """Loss and gradients in train mode, then one optimizer step; see parity.train_parts.
    reference: float64 gradients of both twins (train_parts.float64_gradients), for the
    max-pool rule of a float32 check."""
    from parity.train_parts import loss_grads_step

    tol_for = functools.partial(_tol_for, defaults=defaults)
    return loss_grads_step(t, j, batch, cfg, tols, compare, tol_for, Row, reference=reference)


def run_check(cfg, batch: dict | None = None, *, seed: int = 0, direction: str = "torch2jax",
              weights=None, tols: dict[str, float] | None = None, perturb=None,
              train: bool = True, precision: str = DEFAULT_PRECISION,
              torch_device: str = "cpu") -> list[Row]:
    """All rows for `cfg` (made parity-safe). `perturb(t, j)` may alter a twin after conversion
    (before any cast to float64, so every run of the check sees it).

    torch_device: where pmtorch's twin runs ("cpu", "cuda", "npu", "auto": pmtorch.device.
    select_device); it is built and converted on the CPU, then moved, and its arrays come back
    to the host for the comparison. JAX runs where JAX_PLATFORMS puts it.

    precision "float64": both twins and the batch in float64, every row twin against twin at
    FLOAT64_TOLS. "float32": every row twin against twin at DEFAULT_TOLS except the gradients
    of the parameters behind a max-pool (MAX_POOLED), which are judged against a float64 run
    of the same twins: `grad/<key>` bounds each twin's float32 error against float64 by
    MAX_POOL_BUDGET (one budget for both twins), `grad64/<key>` the twins' float64 gradients
    against each other at FLOAT64_TOLS."""
    import torch

    from parity import train_parts

    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    from pmtorch.device import DeviceError, select_device

    torch.set_float32_matmul_precision("highest")
    try:
        dev, _ = select_device(torch_device)
    except DeviceError as e:   # pmtorch's message names its own --device flag
        raise DeviceError(str(e).replace("--device", "--torch-device")) from None
    cfg = parity_config(cfg)
    tols = dict(tols or {})
    batch = load_batch(cfg, seed=seed) if batch is None else batch
    with precision_scope("float32"):
        t, j = build_pair(cfg, seed, direction, weights)
        if perturb is not None:
            perturb(t, j)
        t = t.to(dev)
    if precision == "float64":
        with precision_scope("float64"):
            t, j = float64_pair(t, j)
            b64 = float64_batch(batch)
            rows = forward_rows(t, j, b64, tols, FLOAT64_TOLS, metric="rel")
            if train:
                rows += train_rows(t, j, b64, cfg, tols, FLOAT64_TOLS)
        return rows
    reference = None
    if train:
        with precision_scope("float64"):
            t64, j64 = float64_pair(t, j, copy_models=True)
            reference = train_parts.float64_gradients(t64, j64, float64_batch(batch), cfg)
            del t64, j64
    with precision_scope("float32"):
        rows = forward_rows(t, j, batch, tols)
        if train:
            rows += train_rows(t, j, batch, cfg, tols, reference=reference)
    return rows


def first_failure(rows: list[Row]) -> Row | None:
    return next((r for r in rows if not r.ok), None)


def format_table(rows: list[Row]) -> str:
    w = max([len(r.name) for r in rows] + [4])
    lines = [f"{'tap':<{w}}  {'shape':<18} {'max abs':>10} {'max rel':>10} {'tol':>8}  ok"]
    for r in rows:
        shape = "x".join(map(str, r.shape)) or "()"
        tol = f"{r.tol:.0e}" + {"norm": "n", "rel": "r"}.get(r.metric, "")
        lines.append(f"{r.name:<{w}}  {shape:<18} {r.max_abs:>10.3g} {r.max_rel:>10.3g} "
                     f"{tol:>8}  {'ok' if r.ok else 'FAIL'}{'  ' + r.note if r.note else ''}")
    return "\n".join(lines)
