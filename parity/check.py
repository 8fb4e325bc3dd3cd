"""`parity check`: both twins on the same three-frame batch, every tap compared (DESIGN.md Parity).

Numerics policy: float32, dropout / drop-path off (rates set to 0), torch matmul precision
"highest". Parts, each a table row per compared array:

    frame{g}/{tap}       every named intermediate and output, eval mode, frames chained by memory
    frame{g}/memory.*    the memory handed to the next frame
    loss                 clip loss in train mode (BatchNorm batch statistics)
    grad/{torch key}     gradient of each trainable parameter, relative to its norm
    step/{torch key}     each trainable parameter after one optimizer step

Tolerances (DESIGN.md "Tolerances"): taps 1e-5 max abs; gradients 1e-4 relative to the
gradient's norm; parameters after one step (both optimizers fed pmtorch's gradients) 1e-6 max abs;
loss 1e-6 and BatchNorm running statistics 1e-5 relative to their magnitude (table suffix r; n for
norm-relative). `--tol pattern=value` overrides (fnmatch on the row name). The first failing row in table order is named; exit status 1 on any failure.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import json
import warnings
from pathlib import Path

import numpy as np

__all__ = ["Row", "DEFAULT_TOLS", "parity_config", "build_pair", "forward_rows",
           "train_rows", "run_check", "format_table", "first_failure", "main_check", "load_batch"]

DEFAULT_TOLS = {"tap": 1e-5, "loss": 1e-6, "bn": 1e-5, "grad": 1e-4, "step": 1e-6}


@dataclasses.dataclass
class Row:
    """One compared array. `err` is what `tol` bounds: max abs, or for gradients max abs over
    the gradient's L2 norm (`max_rel` column)."""

    name: str
    shape: tuple
    max_abs: float
    max_rel: float
    tol: float
    ok: bool
    metric: str = "abs"
    note: str = ""


def _tol_for(name: str, kind: str, overrides: dict[str, float]) -> float:
    for pat, v in overrides.items():
        if fnmatch.fnmatchcase(name, pat) or name.endswith("/" + pat) or name == pat:
            return v
    return DEFAULT_TOLS[kind]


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


def forward_rows(t, j, batch: dict, tols: dict[str, float]) -> list[Row]:
    """Eval-mode forward of every frame with chained memory; taps, outputs and memory."""
    import jax.numpy as jnp
    import torch

    arrays = _numeric(batch)
    G = next(iter(arrays.values())).shape[0]
    rows, tmem, jmem = [], None, None
    t.eval()
    for g in range(G):
        fr = {k: v[g] for k, v in arrays.items()}
        with torch.no_grad():
            tout, tmem = t(fr, tmem, train=False, taps=True)
        jout, jmem = _jax_forward()(j, {k: jnp.asarray(v) for k, v in fr.items()}, jmem)
        tt, jt = dict(tout.pop("taps")), dict(jout.pop("taps"))
        names = list(tt) + [k for k in jt if k not in tt]
        for k in names:
            n = f"frame{g}/{k}"
            if k not in tt or k not in jt:
                rows.append(Row(n, (), float("inf"), float("inf"), 0.0, False,
                                note=f"tap only in {'pmjax' if k in jt else 'pmtorch'}"))
                continue
            rows.append(compare(n, _np(tt[k]), _np(jt[k]), _tol_for(n, "tap", tols)))
        for k in tout:
            n = f"frame{g}/out.{k}"
            rows.append(compare(n, _np(tout[k]), _np(jout[k]), _tol_for(n, "tap", tols)))
        for k in sorted(tmem):
            n = f"frame{g}/memory.{k}"
            rows.append(compare(n, _np(tmem[k]), _np(jmem[k]), _tol_for(n, "tap", tols)))
    return rows


def train_rows(t, j, batch: dict, cfg, tols: dict[str, float]) -> list[Row]:
    """Loss and gradients in train mode, then one optimizer step; see parity.train_parts."""
    from parity.train_parts import loss_grads_step

    return loss_grads_step(t, j, batch, cfg, tols, compare, _tol_for, Row)


def run_check(cfg, batch: dict | None = None, *, seed: int = 0, direction: str = "torch2jax",
              weights=None, tols: dict[str, float] | None = None, perturb=None,
              train: bool = True) -> list[Row]:
    """All rows for `cfg` (made parity-safe). `perturb(t, j)` may alter a twin after conversion."""
    import torch

    torch.set_float32_matmul_precision("highest")
    cfg = parity_config(cfg)
    tols = dict(tols or {})
    batch = load_batch(cfg, seed=seed) if batch is None else batch
    t, j = build_pair(cfg, seed, direction, weights)
    if perturb is not None:
        perturb(t, j)
    rows = forward_rows(t, j, batch, tols)
    if train:
        rows += train_rows(t, j, batch, cfg, tols)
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


def _parse_tols(items) -> dict[str, float]:
    out = {}
    for it in items or ():
        if "=" not in it:
            raise ValueError(f"--tol {it!r}: expected tap=value")
        k, v = it.split("=", 1)
        out[k.strip()] = float(v)
    return out


# XLA CPU options that cut compile time by about half for these graphs (the cost of a check
# is mostly compiling the three-frame forward and forward + backward): no fusion emitters, no
# LLVM optimisation. Applied by `parity check` unless XLA_FLAGS is already set or
# --xla-defaults is given; numerics stay float32 (the check's rows show the effect, if any).
FAST_COMPILE_FLAGS = ("--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0 "
                      "--xla_llvm_disable_expensive_passes=true")


def use_fast_compile() -> bool:
    """Sets XLA_FLAGS to FAST_COMPILE_FLAGS when unset; effective only before JAX's first
    computation in this process. True when set here."""
    import os

    if os.environ.get("XLA_FLAGS"):
        return False
    os.environ["XLA_FLAGS"] = FAST_COMPILE_FLAGS
    return True


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=1))


def _report(cfg_name: str, direction: str, rows: list[Row], width: str = "full") -> dict:
    bad = first_failure(rows)
    return {"config": cfg_name, "direction": direction, "width": width, "ok": bad is None,
            "first_failure": None if bad is None else bad.name,
            "rows": [dataclasses.asdict(r) for r in rows]}


def main_check(args) -> int:
    """`parity check`: one preset and direction prints the table, several a line per check."""
    if not getattr(args, "xla_defaults", False):
        use_fast_compile()
    from parity import sweep

    names = sweep.resolve_names(["all"] if getattr(args, "all", False) else args.config)
    directions = ["torch2jax", "jax2torch"] if args.direction == "both" else [args.direction]
    width = getattr(args, "width", "full")
    if args.weights is not None and (len(names) > 1 or directions != ["torch2jax"]):
        raise ValueError("--weights is a pmtorch checkpoint of one preset: give one --config "
                         "and --direction torch2jax")
    kw = dict(weights=args.weights, tols=_parse_tols(args.tol), seed=args.seed,
              train=not getattr(args, "forward_only", False), overrides=args.set,
              batch_fn=lambda c: load_batch(c, args.data, args.synthetic, args.seed))
    if len(names) == 1 and len(directions) == 1:
        s, rows = sweep.check_one(names[0], directions[0], width, **kw)
        print(format_table(rows))
        if args.json is not None:
            _write_json(args.json, _report(names[0], directions[0], rows, width))
        bad = first_failure(rows)
        if bad is not None:
            print(f"FAILED: {s.failed} of {len(rows)} rows; first failing tap: {bad.name} "
                  f"(max abs {bad.max_abs:.3g}, tol {bad.tol:g})")
            return 1
        print(f"ok: {len(rows)} rows within tolerance ({directions[0]})")
        return 0
    reports, n_bad = [], 0
    w = max(len(n) for n in names)
    for name in names:
        for d in directions:
            s, rows = sweep.check_one(name, d, width, **kw)
            n_bad += not s.ok
            print(sweep.summary_line(s, w), flush=True)
            reports.append(_report(name, d, rows, width))
    n = len(names) * len(directions)
    if args.json is not None:
        _write_json(args.json, {"ok": n_bad == 0, "checks": reports})
    print(f"{'FAILED' if n_bad else 'ok'}: {n - n_bad} of {n} checks within tolerance "
          f"({width} width)")
    return 1 if n_bad else 0
