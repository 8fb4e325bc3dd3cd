"""Jitted train / eval steps, data parallelism and the epoch loop.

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

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from pmcore.config import Config
from pmcore.contract import model_arrays
from pmcore.errors import NonFiniteError
from pmcore.errors import check_finite_step as _check_finite_step
from pmjax.loss import clip_loss
from pmjax.optim import make_optimizer

__all__ = ["Trainer", "make_mesh", "shard_batch", "replicate", "init_distributed",
           "device_metrics"]


def init_distributed() -> bool:
    """jax.distributed.initialize() when JAX_COORDINATOR_ADDRESS is set; True if multi-host."""
    env = os.environ
    if env.get("JAX_COORDINATOR_ADDRESS") and not jax.distributed.is_initialized():
        jax.distributed.initialize(coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
                                   num_processes=int(env["JAX_NUM_PROCESSES"]),
                                   process_id=int(env["JAX_PROCESS_ID"]))
    return jax.process_count() > 1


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
    metrics = {"loss": loss, "grad_norm": grad_norm, **aux["parts"],
               **device_metrics(aux["outputs"], last)}
    return nnx.state((model, opt)), metrics


def _eval_step(graphdef, cfg: Config, state, batch):
    """Runs the clip in eval mode; returns the last frame's y_hat, pi (and loss with targets)."""
    model, _ = nnx.merge(graphdef, state)
    if "target" in batch:
        loss, aux = clip_loss(model, batch, cfg, train=False)
        out = aux["outputs"]
    else:
        loss, mem, out = jnp.zeros(()), None, None
        G = batch["x_valid"].shape[0]
        for g in range(G):  # the last frame's memory is unused (as clip_loss's trim_last)
            out, mem = model({k: v[g] for k, v in batch.items()}, mem, need_memory=g < G - 1)
    return {"y_hat": out["y_hat"], "pi": out["pi"], "loss": loss}


@functools.lru_cache(maxsize=16)
def compiled_steps(graphdef, cfg: Config, mesh: Mesh | None):
    """(train_step, eval_step) jitted for a graph and config; cached so that every Trainer of
    the same model reuses one compilation."""
    rep = NamedSharding(mesh, P()) if mesh is not None else None
    kw = {"out_shardings": (rep, rep)} if rep is not None else {}
    train = jax.jit(functools.partial(_train_step, graphdef, cfg), donate_argnums=0, **kw)
    ev = jax.jit(functools.partial(_eval_step, graphdef, cfg),
                 **({"out_shardings": rep} if rep is not None else {}))
    return train, ev


class Trainer:
    """Holds the graph definition, the state and the jitted steps of one run.

    `train_step(state, batch, rng) -> (state, metrics)` and `eval_step(state, batch)` are pure
    jitted functions; `step` / `predict` are conveniences that shard the NumPy batch.
    """

    def __init__(self, model, cfg: Config, steps_per_epoch: int, mesh: Mesh | None = None):
        self.cfg, self.mesh = cfg, mesh
        opt = make_optimizer(model, cfg, steps_per_epoch)
        self.graphdef, state = nnx.split((model, opt))
        self.state = replicate(state, mesh)
        self.train_step, self.eval_step = compiled_steps(self.graphdef, cfg, mesh)

    # conveniences ---------------------------------------------------------------------
    def step(self, batch: dict, rng) -> dict:
        self.state, metrics = self.train_step(self.state, shard_batch(batch, self.mesh), rng)
        return metrics

    def predict(self, batch: dict) -> dict:
        return self.eval_step(self.state, shard_batch(batch, self.mesh))

    @property
    def model(self):
        return nnx.merge(self.graphdef, self.state)[0]

    @property
    def step_count(self) -> int:
        return int(nnx.merge(self.graphdef, self.state)[1].step[...])


# ---------------------------------------------------------------------------- epoch loop
class JsonlLog:
    """Appends one JSON object per line (only on process 0)."""

    def __init__(self, path):
        from pathlib import Path
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def write(self, row: dict) -> None:
        import json
        if jax.process_index() != 0:
            return
        clean = {k: (float(v) if hasattr(v, "dtype") or isinstance(v, float) else v)
                 for k, v in row.items()}
        with self.path.open("a") as f:
            f.write(json.dumps(clean) + "\n")


def evaluate(trainer: Trainer, loader, epoch: int = 0, progress: bool = False) -> dict:
    """pmcore.metrics.forecast_metrics of the last frame's focal agent, over a loader."""
    from pmcore.metrics import MetricAccumulator
    from tqdm import tqdm

    acc = MetricAccumulator()
    for batch in tqdm(loader.epoch(epoch), total=len(loader), desc="eval", disable=not progress,
                      leave=False):
        out = jax.device_get(trainer.predict(batch))  # the global batch's (replicated)
        y = batch["target"][-1][:, 0]
        if jax.process_count() > 1:  # this process's rows -> the global batch's, in its order
            from jax.experimental import multihost_utils
            y = np.asarray(multihost_utils.process_allgather(y, tiled=True))
        acc.update(out["y_hat"], out["pi"], y, trainer.cfg.eval)
        # the clip loss of the batch, once per scene: the mean over scenes, as pmtorch
        acc.add({"val_loss": np.full(out["y_hat"].shape[0], float(out["loss"]))})
    result = acc.compute()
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


def check_finite_step(step: int, metrics: dict, batch: dict) -> None:
    """Raises NonFiniteError naming the step and the batch's scenario ids when the loss or the
    gradient norm of a train step is NaN or infinite (pmcore.errors.check_finite_step on the
    host values)."""
    values = {k: float(v) for k, v in jax.device_get(
        {k: metrics[k] for k in ("loss", "grad_norm") if k in metrics}).items()}
    _check_finite_step(step, values, batch)


def check_finite_eval(step: int, metrics: dict) -> None:
    bad = {k: v for k, v in metrics.items() if isinstance(v, float) and not np.isfinite(v)}
    if bad:
        raise NonFiniteError(f"validation after train step {step}: non-finite {bad}; training "
                             "stops here and no best checkpoint holds this step")


def _loader_state(loader) -> dict | None:
    """{"loader": the loader's resume state} for the checkpoint meta (pmjax.data.GrainLoader)."""
    return {"loader": loader.state()} if hasattr(loader, "state") else None


def fit(trainer: Trainer, train_loader, out_dir, val_loader=None, checkpointer=None,
        start_epoch: int = 0, start_batch: int = 0, progress: bool = True, echo=None) -> dict:
    """Epochs of train steps with JSONL logging (`<out>/log.jsonl`, pmcore.rundata: train rows
    at step 1, every `train.log_every` steps and at each epoch's last step, "split": "train";
    validation rows "split": "val"), checkpoints every `train.ckpt_every_steps` and at each
    epoch end, validation + best-k every `train.eval_every_epochs`; each validation is printed
    as one line (pmcore.rundata.val_summary) through `echo` (default print, on process 0).
    Resumes at (start_epoch, start_batch); returns the last validation metrics. A non-finite
    loss, gradient norm or validation metric raises NonFiniteError before it is logged or
    checkpointed."""
    import time
    from pathlib import Path
    from tqdm import tqdm

    from pmcore.rundata import LOG_NAME, val_summary
    from pmjax.optim import lr_at_epoch

    t = trainer.cfg.train
    log = JsonlLog(Path(out_dir) / LOG_NAME)
    if echo is None:
        echo = print if jax.process_index() == 0 else (lambda *a, **k: None)
    # "rbg" keys: the dropout masks of the train step compile about 3x faster on CPU than with
    # the default threefry (pmjax bench --prng rbg); the stream is still a pure function of the seed.
    rng = jax.random.key(t.seed, impl="rbg")
    last_val: dict = {}
    done, first = False, True
    for epoch in range(start_epoch, t.epochs):
        lr = float(lr_at_epoch(t, epoch))
        skip = start_batch if epoch == start_epoch else 0  # not built (loader.epoch's start)
        bar = tqdm(train_loader.epoch(epoch, skip), total=len(train_loader), initial=skip,
                   desc=f"epoch {epoch}", disable=not progress or jax.process_index() != 0)
        t0 = time.perf_counter()
        for i, batch in enumerate(bar, start=skip):
            if first:
                echo(COMPILE_NOTE)
                first = False
            metrics = trainer.step(batch, rng)
            step = trainer.step_count
            check_finite_step(step, metrics, batch)
            if step % max(t.log_every, 1) == 0 or step == 1 or i == len(train_loader) - 1:
                row = {k: float(v) for k, v in jax.device_get(metrics).items()}
                log.write({"step": step, "epoch": epoch, "split": "train", "lr": lr, **row,
                           "time_s": time.perf_counter() - t0})
                bar.set_postfix(loss=f"{row['loss']:.3f}", ade=f"{row['minADE6']:.2f}")
            if checkpointer and t.ckpt_every_steps and step % t.ckpt_every_steps == 0:
                checkpointer.save(trainer, epoch, i + 1, extra=_loader_state(train_loader))
            if t.max_steps and step >= t.max_steps:
                done = True
                break
        finished_epoch = not done
        if checkpointer:
            checkpointer.save(trainer, epoch + 1 if finished_epoch else epoch,
                              0 if finished_epoch else i + 1, extra=_loader_state(train_loader))
        last_epoch = epoch == t.epochs - 1 or done
        if val_loader is not None and ((t.eval_every_epochs and (epoch + 1) % t.eval_every_epochs
                                        == 0) or last_epoch):
            last_val = evaluate(trainer, val_loader, progress=progress)
            check_finite_eval(trainer.step_count, last_val)
            log.write({"step": trainer.step_count, "epoch": epoch, "split": "val", **last_val})
            echo(val_summary("pmjax train", trainer.step_count, epoch, last_val))
            if checkpointer:
                checkpointer.save(trainer, epoch + 1, 0, metrics=last_val, best=True)
        if done:
            break
    return last_val
