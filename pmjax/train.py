"""Jitted train / eval steps, data parallelism and `fit` (the run's meaning and its epoch
loop: pmcore.trainspec.run_epochs; `fit`, `evaluate` and `run_clip` have pmtorch.train's
signatures and results).

The state is the nnx.State of (model, optimizer): params, BatchNorm stats, the Frozen LLM
arrays, the optax state and the step count. `train_step(state, batch, rng)` is a pure jitted
function (state donated); the dropout key of a step is `fold_in(rng, step)`.

Data parallelism: `make_mesh()` spans all devices on axis "data"; `shard_batch` puts axis 1
(B) of every (G, B, ...) array on that axis and the state is replicated. The step is written on
the global batch, so BatchNorm statistics and the loss mean are global (SyncBatchNorm
semantics) and sharded results equal single-device ones.

Multi-host: start one process per host with the same command and
    JAX_COORDINATOR_ADDRESS=host0:1234 JAX_NUM_PROCESSES=P JAX_PROCESS_ID=i pmjax train ...
`init_distributed()` then calls `jax.distributed.initialize()`; each process loads its shard
of the data (BatchLoader rank = process index, world = P) and `shard_batch` assembles the
global batch with `jax.make_array_from_process_local_data`. Only process 0 writes logs.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from pmcore.config import Config
from pmcore.contract import model_arrays
from pmcore.rundata import LOG_NAME
from pmcore.trainspec import (LOSS_PARTS, JsonlLog, ResumePoint, check_finite_eval, finish_log,
                              frames_run, run_epochs)
from pmjax.loss import clip_loss, has_streams
from pmjax.optim import make_optimizer
from pmjax.programs import PROGRAMS, Programs

__all__ = ["DistInfo", "init_distributed", "Trainer", "make_mesh", "shard_batch", "replicate",
           "device_metrics", "run_clip", "evaluate", "fit", "check_finite_eval"]


@dataclasses.dataclass
class DistInfo:
    """rank (process index), world (process count) and the device mesh (None: one device)."""

    rank: int = 0
    world: int = 1
    mesh: Mesh | None = None
    message: str = ""

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistInfo:
    """jax.distributed.initialize() when JAX_COORDINATOR_ADDRESS is set; a mesh over every
    device when there are several."""
    env = os.environ
    if env.get("JAX_COORDINATOR_ADDRESS") and not jax.distributed.is_initialized():
        jax.distributed.initialize(coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
                                   num_processes=int(env["JAX_NUM_PROCESSES"]),
                                   process_id=int(env["JAX_PROCESS_ID"]))
    mesh = make_mesh() if jax.device_count() > 1 else None
    return DistInfo(jax.process_index(), jax.process_count(), mesh,
                    f"{jax.device_count()} {jax.default_backend()} device(s), process "
                    f"{jax.process_index()}/{jax.process_count()}")


def make_mesh(devices=None) -> Mesh:
    devices = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devices.reshape(-1), ("data",))


def shard_batch(batch: dict, mesh: Mesh | None) -> dict:
    """Numeric (G, B, ...) arrays on the mesh, B split over "data" (global B per process count)."""
    arrays = model_arrays(batch)
    if mesh is None:
        return {k: jnp.asarray(v) for k, v in arrays.items()}
    n = mesh.devices.size
    out = {}
    for k, v in arrays.items():
        spec = NamedSharding(mesh, P(None, "data"))
        if jax.process_count() > 1:
            out[k] = jax.make_array_from_process_local_data(spec, np.asarray(v))
        else:
            if v.shape[1] % n:
                raise ValueError(f"batch size {v.shape[1]} ({k}) is not a multiple of the "
                                 f"{n} devices")
            out[k] = jax.device_put(v, spec)
    return out


def replicate(tree, mesh: Mesh | None):
    """The arrays of `tree` committed to the mesh (replicated), or without a mesh to the device
    each one is on. Committed either way, so that a fresh state, a step's output and a state
    restored from a checkpoint (orbax commits what it reads) present the jitted steps with the
    same argument placement: an uncommitted fresh state and a committed restored one would
    compile the train step twice."""
    if mesh is None:
        return jax.tree.map(lambda x: jax.device_put(x, x.sharding)
                            if isinstance(x, jax.Array) else x, tree)
    return jax.device_put(tree, NamedSharding(mesh, P()))


def device_metrics(outputs: dict, frame: dict) -> dict:
    """minADE6 / minFDE6 of the focal agent (all K modes), mean over B, on device."""
    y = frame["target"][:, 0]
    d = jnp.linalg.norm(outputs["y_hat"] - y[:, None], axis=-1)            # (B, K, F)
    return {"minADE6": d.mean(-1).min(-1).mean(), "minFDE6": d[..., -1].min(-1).mean()}


def _train_step(graphdef, cfg: Config, state, batch, rng):
    model, opt = nnx.merge(graphdef, state)
    key = jax.random.fold_in(rng, opt.step[...])

    def loss_fn(m):
        return clip_loss(m, batch, cfg, train=True, key=key)

    (loss, aux), grads = nnx.value_and_grad(
        loss_fn, argnums=nnx.DiffState(0, nnx.Param), has_aux=True)(model)
    grad_norm = jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree.leaves(grads)))
    opt.update(model, grads)
    last = {k: v[-1] for k, v in batch.items()}
    # pmcore.trainspec.TRAIN_METRICS, as pmtorch.train.train_step
    metrics = {"loss": loss, "grad_norm": grad_norm, **{k: aux["parts"][k] for k in LOSS_PARTS},
               **device_metrics(aux["outputs"], last)}
    return nnx.state((model, opt)), metrics


def compiled_steps(model_graph, opt_graph, cfg: Config, steps_per_epoch: int,
                   mesh: Mesh | None, programs: Programs = PROGRAMS):
    """The train step jitted for a model graph, config, epoch length and mesh, shared through
    `programs` (pmjax.programs) by every Trainer with that key; `opt_graph` (the graph of the
    (model, optimizer) pair the first such Trainer holds) is what the program merges states
    with."""
    def build():
        rep = NamedSharding(mesh, P()) if mesh is not None else None
        kw = {"out_shardings": (rep, rep)} if rep is not None else {}
        return jax.jit(functools.partial(_train_step, opt_graph, cfg), donate_argnums=0, **kw)
    return programs.get(("train_step", model_graph, cfg, int(steps_per_epoch), mesh), build)


def _eval_clip(graphdef, state, batch):
    """Eval mode: the last frame's y_hat, pi and (with targets) the clip loss."""
    model = nnx.merge(graphdef, state)
    if "target" in batch:
        loss, aux = clip_loss(model, batch, None, train=False)
        out = aux["outputs"]
    else:
        loss, mem, out = jnp.zeros(()), None, None
        run = frames_run(batch["x_valid"].shape[0], has_streams(model))
        for g in run:  # the last frame's memory is unused (as clip_loss's trim_last)
            out, mem = model({k: v[g] for k, v in batch.items()}, mem, need_memory=g != run[-1])
    return {"y_hat": out["y_hat"], "pi": out["pi"], "loss": loss}


def _eval_program(graphdef, mesh: Mesh | None):
    """The jitted eval clip of a model graph on a mesh (pmjax.programs key "eval_clip")."""
    def build():
        rep = NamedSharding(mesh, P()) if mesh is not None else None
        return jax.jit(functools.partial(_eval_clip, graphdef),
                       **({"out_shardings": rep} if rep is not None else {}))
    return PROGRAMS.get(("eval_clip", graphdef, mesh), build)


def _eval_fn(model, mesh: Mesh | None):
    """batch -> the host outputs of _eval_clip, for the model's present state."""
    graphdef, state = nnx.split(model)
    program, state = _eval_program(graphdef, mesh), replicate(state, mesh)

    def run(batch: dict) -> dict:
        out = program(state, shard_batch(batch, mesh))
        return {k: np.asarray(v) for k, v in jax.device_get(out).items()}
    return run


def run_clip(model, batch: dict, mesh: Mesh | None = None) -> dict:
    """Eval-mode forward over the clip; the last frame's outputs (NumPy "y_hat", "pi")."""
    out = _eval_fn(model, mesh)(batch)
    return {"y_hat": out["y_hat"], "pi": out["pi"]}


class Trainer:
    """Holds the graph definition, the state and the jitted train step of one run (fit's
    steps; evaluation runs on `trainer.model` through `evaluate` / `run_clip`).

    `train_step(state, batch, rng) -> (state, metrics)` is a pure jitted function, shared by
    every Trainer of an equal model, config, epoch length and mesh through `programs`
    (pmjax.programs); `step` is a convenience that shards the NumPy batch.
    """

    def __init__(self, model, cfg: Config, steps_per_epoch: int, mesh: Mesh | None = None,
                 programs: Programs = PROGRAMS):
        self.cfg, self.mesh = cfg, mesh
        opt = make_optimizer(model, cfg, steps_per_epoch)
        self.graphdef, state = nnx.split((model, opt))
        self.state = replicate(state, mesh)
        self.train_step = compiled_steps(nnx.graphdef(model), self.graphdef, cfg,
                                         steps_per_epoch, mesh, programs)

    # conveniences ---------------------------------------------------------------------
    def step(self, batch: dict, rng) -> dict:
        self.state, metrics = self.train_step(self.state, shard_batch(batch, self.mesh), rng)
        return metrics

    @property
    def model(self):
        return nnx.merge(self.graphdef, self.state)[0]

    @property
    def step_count(self) -> int:
        return int(nnx.merge(self.graphdef, self.state)[1].step[...])


# ---------------------------------------------------------------------------- epoch loop
def evaluate(model, batches, cfg, info: DistInfo | None = None, on_batch=None) -> dict:
    """forecast metrics of the last frame's focal agent (pmcore.metrics) over `batches`, and
    val_loss (the clip loss once per scene); on_batch(batch, outputs) sees each batch's host
    outputs. The same signature and result as pmtorch.train.evaluate."""
    from pmcore.metrics import MetricAccumulator

    info = info or DistInfo()
    acc, run = MetricAccumulator(), _eval_fn(model, info.mesh)
    for batch in batches:
        out = run(batch)
        if on_batch is not None:
            on_batch(batch, out)
        if "target" in batch:
            y = batch["target"][-1][:, 0]
            if info.world > 1:  # this process's rows -> the global batch's, in its order
                from jax.experimental import multihost_utils
                y = np.asarray(multihost_utils.process_allgather(y, tiled=True))
            acc.update(out["y_hat"], out["pi"], y, cfg.eval)
            acc.add({"val_loss": np.full(out["y_hat"].shape[0], float(out["loss"]))})
    result = acc.compute()
    if "minADE6" in result:
        result.setdefault("val_loss", float("nan"))
    return result


# XLA's SlowCompilationAlarm logs "Very slow compile? If you want to file a bug ..." between
# asterisks when one compilation takes over 2 minutes (a fixed timer in
# xla/service/slow_operation_alarm.cc, no flag sets it); on a small CPU the first train step
# can take that long, so the line printed before it says what the notice means.
COMPILE_NOTE = ("pmjax train: compiling the train step (once per run, or loaded with "
                "--compile-cache); minutes on a small CPU. XLA's 'Very slow compile? If you "
                "want to file a bug ...' notice after 2 min is a timer, not an error: the "
                "compile goes on.")


def _resume(trainer, ck, resume, out, loader, echo) -> ResumePoint:
    """Restores `resume` ("latest": the newest intact checkpoint of <out>/checkpoints, or a
    checkpoint folder) into trainer; the point it restored (step 0 when there is none)."""
    from pmjax.checkpoint import Checkpointer

    src = ck if str(resume) == "latest" else Checkpointer(Path(resume))
    try:
        if src is None or not src.candidates():
            where = out / "checkpoints" if out is not None else resume
            echo(f"pmjax train: --resume: no checkpoint in {where}; starting at step 0")
            return ResumePoint()
        meta = src.restore_newest(trainer)
    finally:
        if src is not None and src is not ck:
            src.close()
    point = ResumePoint.from_meta(meta)
    if hasattr(loader, "restore"):
        loader.restore(meta.get("loader"))  # the Grain iterator's saved state
    echo(point.resumed("pmjax train", meta["restored_from"]))
    return point


def fit(model, cfg, train_loader, val_loader=None, out_dir=None, info: DistInfo | None = None,
        resume=None, progress: bool = True, echo=print) -> dict:
    """Training over pmcore.trainspec.run_epochs (frames, log rows, schedule, resume point).
    Trains `model` in place (its state is the trained one on return); orbax checkpoints under
    <out>/checkpoints every train.ckpt_every_steps and at each epoch end, the best
    train.keep_best by validation minADE6; each validation printed as one line
    (pmcore.rundata.val_summary) through `echo` (process 0).
    resume: "latest" or a checkpoint folder; the log is cut back to the restored step.
    A non-finite loss, gradient norm or validation metric raises NonFiniteError before it is
    logged or checkpointed.
    Returns {"step", "epoch", "history": [val rows], "best": folder or None, "complete"}, the
    same signature and result as pmtorch.train.fit.
    """
    from pmjax.checkpoint import Checkpointer

    info = info or DistInfo()
    t = cfg.train
    out = Path(out_dir) if out_dir is not None else None
    if not info.main:
        echo = lambda *a, **k: None  # noqa: E731
    trainer = Trainer(model, cfg, len(train_loader), mesh=info.mesh)
    log = JsonlLog(out / LOG_NAME if out is not None and info.main else None)
    ck = Checkpointer(out / "checkpoints", keep_best=t.keep_best) if out is not None else None
    # "rbg" keys: the dropout masks of the train step compile about 3x faster on CPU than with
    # the default threefry (pmjax bench --prng rbg); the stream is still a pure function of the seed.
    rng = jax.random.key(t.seed, impl="rbg")

    def save(p: ResumePoint, metrics=None):
        if ck is not None:
            extra = {"loader": train_loader.state()} if hasattr(train_loader, "state") else None
            ck.save(trainer, p.epoch, p.batch_in_epoch, metrics=metrics, extra=extra,
                    best=metrics is not None)

    point = ResumePoint()
    try:
        if resume is not None:
            point = _resume(trainer, ck, resume, out, train_loader, echo)
            if point.settle("pmjax train", log.path, t.epochs, out, echo):
                nnx.update(model, nnx.state(trainer.model))
                return point.finished()
        res = run_epochs("pmjax train", cfg, train_loader, val_loader, point, log,
                         step=lambda batch: jax.device_get(trainer.step(batch, rng)),
                         evaluate=lambda: evaluate(trainer.model, val_loader.epoch(0), cfg,
                                                   info),
                         save=save, first_step_note=COMPILE_NOTE, progress=progress,
                         main=info.main, echo=echo)
    finally:
        if ck is not None:
            ck.close()
    nnx.update(model, nnx.state(trainer.model))
    finish_log("pmjax train", log, out, cfg, echo)
    res["best"] = str(ck.directory / "best") if ck is not None and ck.best.all_steps() else None
    return res
