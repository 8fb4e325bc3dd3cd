"""Training and evaluation: steps, `fit` (its epoch loop: pmcore.trainspec.run_epochs),
checkpoints, DDP via torchrun (the run's meaning: pmcore.trainspec; `fit`, `evaluate` and
`run_clip` have pmjax.train's signatures and results).

A batch is the NumPy dict of pmcore.batching.collate ((G, B, ...) arrays + META_FIELDS).
Data parallelism: `init_distributed` reads torchrun's environment (RANK, WORLD_SIZE,
LOCAL_RANK), picks the device and the backend (hccl / nccl / gloo); BatchNorm statistics are
synchronised across processes (layers.BatchNorm), each rank reads its shard of the epoch
order (pmcore.batching.shard_indices through BatchLoader(rank=, world=)).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from pmcore.contract import model_arrays
from pmcore.metrics import MetricAccumulator, forecast_metric_values
from pmcore.rundata import LOG_NAME
from pmcore.trainspec import (LOSS_PARTS, JsonlLog, ResumePoint, finish_log, frames_run,
                              run_epochs, streams_on)

from .checkpoint import (BestK, CheckpointError, restore_newest, resume_candidates, save_last,
                         _paths)
from .device import distributed_backend, select_device
from .layers import set_sync_batchnorm
from .loss import clip_loss, others_count
from .model import to_tensors
from .optim import clip_gradients, make_optimizer, set_lr

__all__ = ["DistInfo", "init_distributed", "ClipRunner", "wrap_model", "train_step",
           "run_clip", "evaluate", "fit"]


@dataclasses.dataclass
class DistInfo:
    """rank, world size, local rank and this process's device."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device("cpu"))
    message: str = ""

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_request: str = "auto") -> DistInfo:
    """One process of a torchrun job (or a single process when WORLD_SIZE is unset/1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    device, msg = select_device(device_request, local_rank=local)
    if world > 1 and not dist.is_initialized():
        backend = distributed_backend(device)
        dist.init_process_group(backend=backend, rank=rank, world_size=world)
        msg += f"; distributed {backend}, rank {rank}/{world}"
    return DistInfo(rank, world, local, device, msg)


class ClipRunner(nn.Module):
    """The whole clip (G frames with memory) as one forward, so that DDP sees one call."""

    def __init__(self, model, cfg):
        super().__init__()
        self.model = model
        self.cfg = cfg

    def forward(self, arrays: dict, others_denominators=None):
        return clip_loss(self.model, arrays, self.cfg, others_denominators)


def wrap_model(model, info: DistInfo) -> nn.Module:
    """ClipRunner, inside DistributedDataParallel when world > 1 (BatchNorm synchronised)."""
    runner = ClipRunner(model, model.cfg)
    if info.world > 1:
        # BatchNorm statistics travel on a group of their own, so that their all-reduces
        # (forward and backward) never interleave with DDP's gradient buckets.
        set_sync_batchnorm(model, True, dist.new_group(list(range(info.world))))
        ids = [info.device.index] if info.device.type in ("cuda", "npu") else None
        runner = nn.parallel.DistributedDataParallel(runner, device_ids=ids)
    return runner


def _reduce_dtype(device) -> torch.dtype:
    """float64 for the all-reduced statistics, float32 on NPU (HCCL's float64 support varies)."""
    return torch.float32 if torch.device(device).type == "npu" else torch.float64


def _arrays(batch: dict, device) -> dict[str, torch.Tensor]:
    return to_tensors(model_arrays(batch), device)


def _global_denominators(arrays: dict, cfg, world: int):
    """Per frame: global count of valid other-agent targets / world (None on one process)."""
    if world <= 1:
        return None
    tv = arrays["target_valid"]                                              # (G, B, N, F)
    counts = torch.stack([others_count({"target_valid": tv[g]})
                          for g in range(cfg.data.num_frames)]).to(_reduce_dtype(tv.device))
    dist.all_reduce(counts)
    return [c / world for c in counts]


def train_step(runner: nn.Module, optimizer, batch: dict, cfg, info: DistInfo | None = None
               ) -> dict[str, float]:
    """zero_grad, clip loss (summed over frames), backward, clip at cfg.train.grad_clip, step."""
    info = info or DistInfo()
    model = getattr(runner, "module", runner).model
    model.train()
    arrays = _arrays(batch, info.device)
    dens = _global_denominators(arrays, cfg, info.world)
    optimizer.zero_grad(set_to_none=True)
    loss, aux = runner(arrays, dens)
    loss.backward()
    params = [p for g in optimizer.param_groups for p in g["params"]]
    norm = clip_gradients(params, cfg.train.grad_clip)
    optimizer.step()
    # pmcore.trainspec.TRAIN_METRICS, as pmjax.train._train_step
    row = {"loss": loss.detach(), **{k: aux["parts"][k].detach() for k in LOSS_PARTS},
           **_batch_metrics(aux["outputs"], arrays["target"][-1][:, 0])}
    vals = torch.stack([torch.as_tensor(v, dtype=_reduce_dtype(info.device), device=info.device)
                        for v in row.values()])
    if info.world > 1:
        dist.all_reduce(vals)
        vals /= info.world
    out = dict(zip(row, vals.tolist()))
    out["grad_norm"] = norm
    return out


@torch.no_grad()
def _batch_metrics(out: dict, y: torch.Tensor) -> dict:
    """minADE6 / minFDE6 of the focal agent (all K modes) on a train batch, mean over B."""
    d = torch.linalg.vector_norm(out["y_hat"].detach() - y[:, None], dim=-1)   # (B, K, F)
    return {"minADE6": d.mean(-1).min(-1).values.mean(),
            "minFDE6": d[..., -1].min(-1).values.mean()}


@torch.no_grad()
def _eval_clip(model, batch: dict, device) -> tuple[dict, float | None]:
    """Eval-mode clip: (the last frame's outputs as numpy, the clip loss, None without
    targets). With targets it is clip_loss's forward (its outputs are run_clip's: in eval mode a
    model without streams reads nothing of the earlier frames)."""
    if "target" not in batch:
        return run_clip(model, batch, device), None
    model.eval()
    loss, aux = clip_loss(model, _arrays(batch, device), model.cfg)
    return {k: v.float().cpu().numpy() for k, v in aux["outputs"].items()
            if torch.is_tensor(v)}, float(loss)


@torch.no_grad()
def run_clip(model, batch: dict, device=None):
    """Eval-mode forward over the G frames; returns the last frame's outputs (numpy)."""
    model.eval()
    arrays = _arrays(batch, device or model.actor_type_embed.device)
    memory, out, m = None, None, model.cfg.model
    run = frames_run(model.cfg.data.num_frames, streams_on(m.scene_stream, m.trajectory_stream))
    for g in run:
        out, memory = model({k: v[g] for k, v in arrays.items()}, memory,
                            need_memory=g != run[-1])
    return {k: v.float().cpu().numpy() for k, v in out.items() if torch.is_tensor(v)}


def evaluate(model, batches, cfg, info: DistInfo | None = None, on_batch=None) -> dict:
    """forecast metrics of the last frame's focal agent (pmcore.metrics), summed over ranks."""
    info = info or DistInfo()
    acc = MetricAccumulator()
    for batch in batches:
        out, loss = _eval_clip(model, batch, info.device)
        if on_batch is not None:
            on_batch(batch, out)
        if "target" in batch:
            acc.update(out["y_hat"], out["pi"], batch["target"][-1][:, 0], cfg.eval)
            # the clip loss of the batch, once per scene: the mean over scenes, as pmjax
            acc.add({"val_loss": np.full(out["y_hat"].shape[0], loss)})
    if info.world > 1:  # the same names on every rank, even one that saw no target
        K, F_ = cfg.model.num_modes, cfg.data.future_steps
        names = sorted([*forecast_metric_values(np.zeros((1, K, F_, 2)), np.zeros((1, K)),
                                                np.zeros((1, F_, 2)), cfg.eval), "val_loss"])
        arr = np.array([[acc.sums.get(n, 0.0) for n in names],
                        [acc.counts.get(n, 0) for n in names]], np.float64)
        t = torch.from_numpy(arr).to(device=info.device, dtype=_reduce_dtype(info.device))
        dist.all_reduce(t)
        acc = MetricAccumulator.from_state(names, t.cpu().numpy())
    result = acc.compute()
    if "minADE6" in result:
        result.setdefault("val_loss", float("nan"))
    return result


def _resume_list(resume, out: Path | None) -> list[Path]:
    """The checkpoints to try for `resume`: "latest" -> those of <out>/checkpoints, newest
    first; a path -> that one, then the others of its folder."""
    if str(resume) == "latest":
        return resume_candidates(out / "checkpoints") if out is not None else []
    path = Path(resume)
    if path.is_dir():
        return resume_candidates(path)
    if not any(p.exists() for p in _paths(path)):
        raise CheckpointError(f"--resume {path}: no such checkpoint ({_paths(path)[0].name} / "
                              f"{_paths(path)[1].name})")
    base = _paths(path)[0].with_suffix("")
    return [base] + [c for c in resume_candidates(base.parent) if c != base]


def fit(model, cfg, train_loader, val_loader=None, out_dir: str | Path | None = None,
        info: DistInfo | None = None, resume: str | Path | None = None, progress: bool = True,
        echo=print) -> dict:
    """Training over pmcore.trainspec.run_epochs (frames, log rows, schedule, resume point).
    Trains `model` in place; checkpoints `last` (every epoch and every train.ckpt_every_steps;
    the one before is kept as `prev`) and the best train.keep_best by validation minADE6.

    train_loader / val_loader: pmcore.batching.BatchLoader (anything with `.epoch(e)` and len).
    resume: "latest" (the newest intact checkpoint of <out>/checkpoints) or a checkpoint path
    (then the others of its folder if it is damaged); the log is cut back to the restored step.
    A non-finite loss, gradient norm or validation metric raises NonFiniteError before it is
    logged or checkpointed.
    Returns {"step", "epoch", "history": [val rows], "best": path or None, "complete"}:
    complete is True when nothing was left to train (a restored run at its last epoch's end).
    The same signature and result as pmjax.train.fit.
    """
    info = info or DistInfo()
    tc = cfg.train
    model.to(info.device)
    runner = wrap_model(model, info)
    opt = make_optimizer(model, tc)
    out = Path(out_dir) if out_dir is not None else None
    log = JsonlLog(out / LOG_NAME if out is not None and info.main else None)
    best = BestK(out / "checkpoints", tc.keep_best) if out is not None and info.main else None
    point = ResumePoint()
    if resume is not None:
        candidates = _resume_list(resume, out)
        if candidates:
            used, side = restore_newest(candidates, model, opt)
            point = ResumePoint.from_meta(side)
            echo(point.resumed("pmtorch train", used))
        else:
            echo(f"pmtorch train: --resume: no checkpoint in {out / 'checkpoints'}; starting "
                 "at step 0")
        if point.settle("pmtorch train", log.path, tc.epochs, out, echo):
            return point.finished()

    def save(p: ResumePoint, metrics=None):
        if not (info.main and out is not None):
            return
        meta = p.meta(tc.seed, info.world, train_loader)
        if metrics is None:
            save_last(out / "checkpoints", model, opt, meta)
        elif best is not None and "minADE6" in metrics:
            best.consider(metrics["minADE6"], f"step{p.step:08d}", model, opt,
                          {**meta, "metrics": metrics})

    res = run_epochs("pmtorch train", cfg, train_loader, val_loader, point, log,
                     step=lambda batch: train_step(runner, opt, batch, cfg, info),
                     evaluate=lambda: evaluate(model, val_loader.epoch(0), cfg, info),
                     save=save, set_lr=lambda lr: set_lr(opt, lr), progress=progress,
                     main=info.main, echo=echo)
    finish_log("pmtorch train", log, out, cfg, echo)
    res["best"] = str(best.best) if best is not None and best.best else None
    return res
