"""What a training run means, once for both twins: which frames carry a loss, the loss-part and
log names, the learning-rate schedule, when a row is logged or a validation runs, and where a
resumed run starts. pmjax.train and pmtorch.train implement only the steps.

Frames (UPSTREAM_SPEC D.2): a stream model (`model.scene_stream` or `model.trajectory_stream`)
runs the G frames of a clip in order with the undetached memory and sums the G frame losses
(RealMotion); a model without streams runs and trains the last frame only (upstream
BaseLightningModule, used by the `_I` models: `data[-1]`).

The log (`<out>/log.jsonl`, pmcore.rundata.LOG_NAME): one JSON object per line. A train row is
TRAIN_ROW in that order (written at step 1, every `train.log_every` steps and at each epoch's
last batch); a validation row is ("step", "epoch", "split": "val", the metrics of
pmcore.metrics and "val_loss").

The epoch loop (`run_epochs`) is written once here: both twins' `fit` hand it their train step,
their validation and their checkpoint writer as functions; `finish_log` plots the learning
curve after it.

Resume: a checkpoint's metadata holds a ResumePoint (step, epoch, batch_in_epoch: the next
batch to train) with the data seed and the world size; `ResumePoint.meta` is the one place that
writes these keys and `ResumePoint.from_meta` the one that reads them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

__all__ = ["LOSS_PARTS", "FRAME_KEYS", "TRAIN_METRICS", "TRAIN_ROW", "streams_on",
           "frames_trained", "frames_run", "warmup_epochs", "lr_at_epoch", "JsonlLog",
           "train_row", "val_row", "log_due", "eval_due", "ResumePoint", "next_position",
           "check_finite_eval", "run_epochs", "finish_log"]

LOSS_PARTS = ("reg_loss", "cls_loss", "others_reg_loss")
FRAME_KEYS = ("loss", *LOSS_PARTS)   # one trained frame's losses (aux["frames"] of clip_loss)
TRAIN_METRICS = ("loss", "grad_norm", *LOSS_PARTS, "minADE6", "minFDE6")
TRAIN_ROW = ("step", "epoch", "split", "lr", *TRAIN_METRICS, "time_s")


def streams_on(scene_stream: bool, trajectory_stream: bool) -> bool:
    return bool(scene_stream or trajectory_stream)


def frames_trained(num_frames: int, streams: bool) -> list[int]:
    """The frames whose losses are summed: all G with streams, else only the last."""
    return list(range(num_frames)) if streams else [num_frames - 1]


def frames_run(num_frames: int, streams: bool) -> list[int]:
    """The frames a training or evaluation clip runs: the same as frames_trained (without
    streams no frame reads the memory of another, so the earlier frames are not run)."""
    return frames_trained(num_frames, streams)


def warmup_epochs(t) -> int:
    return int(round(t.epochs * t.warmup_ratio))


def lr_at_epoch(t, epoch, xp=None):
    """WarmupCosLR stepped per epoch (UPSTREAM_SPEC D.3): lr (e+1)/W for e < W, then
    min_lr + (lr - min_lr)(1 + cos(pi (e-W)/(E-W)))/2. `t`: a TrainConfig.

    Without `xp`, `epoch` is a number and a float is returned; with an array namespace
    (`jax.numpy` in an optax schedule) `epoch` may be a traced array, and so is the result."""
    w = warmup_epochs(t)
    span = max(t.epochs - w, 1)
    if xp is None:
        if epoch < w:
            return t.lr * (epoch + 1) / w
        return t.min_lr + 0.5 * (t.lr - t.min_lr) * (1 + math.cos(math.pi * (epoch - w) / span))
    e = xp.asarray(epoch) * 1.0   # float32 from an int32 step; float64 under jax x64
    warm = t.lr * (e + 1.0) / max(w, 1)
    cos = t.min_lr + 0.5 * (t.lr - t.min_lr) * (1.0 + xp.cos(math.pi * (e - w) / span))
    return xp.where(e < w, warm, cos)


class JsonlLog:
    """Appends one JSON object per line to `path`; `path=None` (a process other than the
    first) writes nothing. Values with a dtype (NumPy, JAX or torch scalars) become floats."""

    def __init__(self, path: str | Path | None):
        self.path = Path(path) if path is not None else None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)

    def write(self, row: dict) -> None:
        if self.path is None:
            return
        clean = {k: (float(v) if hasattr(v, "dtype") or isinstance(v, float) else v)
                 for k, v in row.items()}
        with self.path.open("a") as f:
            f.write(json.dumps(clean) + "\n")


def train_row(step: int, epoch: int, lr: float, metrics: dict, time_s: float) -> dict:
    """The train row of the log, TRAIN_ROW in order; `metrics` must hold TRAIN_METRICS (a
    twin whose step reports other names fails here, not in a reader of the log)."""
    missing = [k for k in TRAIN_METRICS if k not in metrics]
    extra = [k for k in metrics if k not in TRAIN_METRICS]
    if missing or extra:
        raise KeyError(f"train step metrics: missing {missing}, unexpected {extra} "
                       f"(pmcore.trainspec.TRAIN_METRICS)")
    vals = {k: float(metrics[k]) for k in TRAIN_METRICS}
    return {"step": int(step), "epoch": int(epoch), "split": "train", "lr": float(lr), **vals,
            "time_s": float(time_s)}


def val_row(step: int, epoch: int, metrics: dict) -> dict:
    return {"step": int(step), "epoch": int(epoch), "split": "val",
            **{k: float(v) for k, v in metrics.items()}}


def log_due(step: int, pos: int, n_batches: int, log_every: int) -> bool:
    """A train row at step 1, every log_every steps and at an epoch's last batch (pos is the
    1-based position of the batch in its epoch)."""
    return step == 1 or step % max(log_every, 1) == 0 or pos == n_batches


def eval_due(epoch: int, last: bool, every: int) -> bool:
    """Validation after every `every` epochs (0: never) and after the last one."""
    return last or bool(every and (epoch + 1) % every == 0)


def next_position(epoch: int, pos: int, n_batches: int) -> tuple[int, int]:
    """(epoch, batch_in_epoch) of the next batch after `pos` batches of `epoch` are done."""
    return (epoch + 1, 0) if pos >= n_batches else (epoch, pos)


@dataclasses.dataclass(frozen=True)
class ResumePoint:
    """Where a run goes on: `step` steps done, the next batch is `batch_in_epoch` of `epoch`."""

    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0

    def meta(self, data_seed: int, world: int = 1, loader=None) -> dict:
        """The resume keys of a checkpoint's metadata (both twins' checkpoints); `loader`: the
        train loader, whose `state()` (pmjax.data / pmtorch.data) is kept as "loader"."""
        out = {"step": int(self.step), "epoch": int(self.epoch),
               "batch_in_epoch": int(self.batch_in_epoch), "data_seed": int(data_seed),
               "world": int(world)}
        if loader is not None and hasattr(loader, "state"):
            out["loader"] = loader.state()
        return out

    @classmethod
    def from_meta(cls, meta: dict) -> "ResumePoint":
        return cls(int(meta.get("step", 0)), int(meta.get("epoch", 0)),
                   int(meta.get("batch_in_epoch", 0)))

    def complete(self, epochs: int) -> bool:
        return self.epoch >= epochs

    def resumed(self, prog: str, source) -> str:
        return (f"{prog}: resumed from {source} at step {self.step}, epoch {self.epoch}, "
                f"batch {self.batch_in_epoch}")

    def finished(self) -> dict:
        """fit's result for a restored run with nothing left to train."""
        return {"step": self.step, "epoch": self.epoch, "history": [], "best": None,
                "complete": True}

    def settle(self, prog: str, log_path, epochs: int, out, echo) -> bool:
        """After a restore: the log cut back to this step (pmcore.rundir.truncate_log; no row
        logged twice), and whether the run has nothing left to train (both said on `echo`)."""
        from pmcore.rundir import truncate_log

        if log_path is not None:
            dropped = truncate_log(log_path, self.step)
            if dropped:
                echo(f"{prog}: dropped {dropped} log rows after step {self.step} from "
                     f"{log_path}")
        if not self.complete(epochs):
            return False
        echo(f"{prog}: the run in {out} is complete (epoch {self.epoch} of {epochs}); nothing "
             "to train")
        return True


def check_finite_eval(step: int, metrics: dict) -> None:
    """NonFiniteError when a validation metric is NaN or infinite: training stops before the
    row is logged or a best checkpoint is written."""
    from pmcore.errors import NonFiniteError

    bad = {k: v for k, v in metrics.items()
           if isinstance(v, (int, float)) and not math.isfinite(v)}
    if bad:
        raise NonFiniteError(f"validation after train step {step}: non-finite {bad}; training "
                             "stops here and no best checkpoint holds this step")


class _Bar:
    """A tqdm bar over an epoch's batches (started at `skip`), or nothing when `show` is off."""

    def __init__(self, n: int, skip: int, epoch: int, show: bool):
        self.bar = None
        if show:
            from tqdm import tqdm
            self.bar = tqdm(total=n, initial=skip, desc=f"epoch {epoch}", leave=False)

    def step(self, metrics: dict) -> None:
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{float(metrics['loss']):.3f}",
                                 ade=f"{float(metrics['minADE6']):.2f}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_epochs(prog: str, cfg, train_loader, val_loader, point: ResumePoint, log: JsonlLog, *,
               step, evaluate, save, set_lr=None, first_step_note: str | None = None,
               progress: bool = True, main: bool = True, echo=print) -> dict:
    """Both twins' epoch loop, from `point` to train.epochs (or train.max_steps).

    step(batch) -> the train step's host metrics (TRAIN_METRICS; floats or NumPy scalars);
    evaluate() -> the validation metrics of the model as it is; save(point, metrics=None)
    checkpoints the model at `point` (with metrics: a best-k candidate); set_lr(lr), when given,
    is called with each epoch's rate (a twin whose schedule is not traced in its optimizer).
    first_step_note is echoed once, before the first step runs. `train_loader`: `len` batches
    per epoch and `.epoch(e, skip)` (pmcore.loader); `val_loader`: `.epoch(0)`, or None.

    Per step: the step count, the non-finite check (pmcore.errors.check_finite_step), a train
    row when log_due, a checkpoint every train.ckpt_every_steps. Per epoch: validation when
    eval_due (checked finite, logged, echoed as pmcore.rundata.val_summary, offered as a best
    checkpoint), then the epoch-end checkpoint. The progress bar shows on the first process
    (`main`) only. Returns {"step", "epoch", "history": [val rows], "complete": False}.
    """
    from pmcore.errors import check_finite_step
    from pmcore.rundata import val_summary

    t = cfg.train
    n = len(train_loader)
    count, history, done, epoch = point.step, [], False, point.epoch
    for epoch in range(point.epoch, t.epochs):
        lr = lr_at_epoch(t, epoch)
        if set_lr is not None:
            set_lr(lr)
        skip = point.batch_in_epoch if epoch == point.epoch else 0  # loader.epoch's start
        bar = _Bar(n, skip, epoch, progress and main)
        t0 = time.perf_counter()
        pos = skip
        for pos, batch in enumerate(train_loader.epoch(epoch, skip), start=skip + 1):
            if first_step_note is not None:
                echo(first_step_note)
                first_step_note = None
            metrics = step(batch)
            count += 1
            check_finite_step(count, {k: float(metrics[k]) for k in ("loss", "grad_norm")
                                      if k in metrics}, batch)
            bar.step(metrics)
            if log_due(count, pos, n, t.log_every):
                log.write(train_row(count, epoch, lr, metrics, time.perf_counter() - t0))
            if t.ckpt_every_steps and count % t.ckpt_every_steps == 0:
                save(ResumePoint(count, *next_position(epoch, pos, n)))
            if t.max_steps and count >= t.max_steps:
                done = True
                break
        bar.close()
        after = ResumePoint(count, *next_position(epoch, pos if done else n, n))
        if val_loader is not None and eval_due(epoch, done or epoch == t.epochs - 1,
                                               t.eval_every_epochs):
            metrics = evaluate()
            check_finite_eval(count, metrics)
            row = val_row(count, epoch, metrics)
            history.append(row)
            log.write(row)
            echo(val_summary(prog, count, epoch, metrics))
            save(after, metrics)
        save(after)
        if done:
            break
    return {"step": count, "epoch": epoch, "history": history, "complete": False}


def finish_log(prog: str, log: JsonlLog, out, cfg, echo=print) -> None:
    """After the loop: the learning curve of the log (pmcore.rundata.CURVE_NAME in `out`),
    titled with the run folder, the twin (`prog`'s first word) and the preset; a log that
    cannot be plotted is said on `echo`. Nothing without a log (no `out`, not process 0)."""
    from pmcore.rundata import CURVE_NAME
    from pmcore.viz import plot_learning_curve

    if out is None or log.path is None or not log.path.exists():
        return
    out = Path(out)
    try:
        plot_learning_curve(log.path, out / CURVE_NAME, title=f"{out.resolve().name}: "
                            f"learning curve ({prog.split()[0]}, {cfg.name})")
    except ValueError as e:
        echo(f"{prog}: no learning curve: {e}")
