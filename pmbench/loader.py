"""`pmcore bench loader`: samples (three-frame clips) per second delivered by each loader, and
where a sample's time goes; `twin_loader` is the same figures for the twin benches' JSON
(`loader`: the twin's own loader, and its train step fed by it against a resident batch).

Stages, in one process on the same scenes: `npz` (np.load + contract check of the preprocessed
scenario), `subscenes` (pmcore.dataset.make_subscenes: what a sample costs every epoch
without the samples built at preprocessing time), `read` (pmcore.samplefile.read_sample of
the built sample: what a sample costs with them), `collate` (pmcore.batching.collate_flat per sample). Loaders:
pmcore.batching.BatchLoader (threads), pmjax.data.GrainLoader and pmtorch.data.TorchLoader
(worker processes), each at 0 workers and at W; the workers' start-up is timed apart from the
steady rate (the first epoch is not counted). The runs of one call are interleaved (loader by
loader, then again), so their ratios are comparable on a shared machine; the load average is
recorded.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

__all__ = ["bench_loader", "format_loader_bench", "add_loader_parser", "run_loader_bench",
           "twin_loader", "fed_vs_resident", "sample_stages", "train_step_overhead"]

LOADERS = ("threads", "grain", "torch")


def _scenes(ds, count: int):
    """(the SceneDataset under `ds`, the indices of its first `count` items): a
    pmbench.batches.CycledDataset (the twin benches' anchor scenes) maps to the scenes it
    cycles."""
    base = getattr(ds, "dataset", ds)
    order = getattr(ds, "order", None) or list(range(len(base)))
    return base, [order[i % len(order)] for i in range(min(count, len(ds)))]


def _stage_times(ds, cfg, count: int, batch: int | None = None) -> dict:
    from pmcore.batching import collate_flat
    from pmcore.dataset import load_scenario_npz, make_subscenes
    from pmcore.samplefile import read_sample

    ds, idx = _scenes(ds, count)
    out = {}
    t0 = time.perf_counter()
    scenarios = [load_scenario_npz(ds.path(i)) for i in idx]
    out["npz"] = (time.perf_counter() - t0) / len(idx)
    t0 = time.perf_counter()
    built = [make_subscenes(s, cfg.data) for s in scenarios]
    out["subscenes"] = (time.perf_counter() - t0) / len(idx)
    if ds.source == "samples":
        t0 = time.perf_counter()
        built = [read_sample(ds._entries[i]["sample"]) for i in idx]
        out["read"] = (time.perf_counter() - t0) / len(idx)
    B = batch or cfg.data.batch_size
    built = built * -(-B // len(built))         # at least one batch
    t0 = time.perf_counter()
    for k in range(0, len(built) - B + 1, B):
        collate_flat(built[k:k + B], cfg)
    out["collate"] = (time.perf_counter() - t0) / (len(built) // B * B)
    return {k: v * 1e3 for k, v in out.items()}


def sample_stages(source: str) -> tuple[str, ...]:
    """The stages of `_stage_times` a loader runs per sample: a built sample is read and
    collated; without built samples (`source` "scenarios") the scenario is read and its
    sub-scenes built first."""
    return ("read", "collate") if source == "samples" else ("npz", "subscenes", "collate")


def _make(kind: str, ds, cfg, workers: int, epochs: int, batch: int | None = None):
    kw = dict(batch_size=batch or cfg.data.batch_size, seed=0, shuffle=True, num_workers=workers)
    if kind == "threads":
        from pmcore.batching import BatchLoader
        return BatchLoader(ds, cfg, **kw)
    if kind == "grain":
        from pmjax.data import GrainLoader
        return GrainLoader(ds, cfg, rank=0, world=1, epochs=epochs, **kw)
    from pmtorch.data import TorchLoader
    return TorchLoader(ds, cfg, epochs=epochs, **kw)


def _rate_of(loader, epochs: int) -> dict:
    """Epoch 0 untimed (the workers' start-up), then `epochs` epochs timed."""
    t0 = time.perf_counter()
    for _ in loader.epoch(0):
        pass
    t1 = time.perf_counter()
    n, t2, b = 0, t1, None
    for e in range(1, epochs + 1):
        for b in loader.epoch(e):
            n += b["x_valid"].shape[1]
            t2 = time.perf_counter()   # at the last batch: not the workers' shut-down after it
    del b   # the last batch's shared-memory block goes before the caller's close()
    return {"samples_per_s": n / (t2 - t1), "first_epoch_s": t1 - t0, "samples": n}


def _rate(kind: str, ds, cfg, workers: int, epochs: int) -> dict:
    loader = _make(kind, ds, cfg, workers, epochs + 1)
    res = _rate_of(loader, epochs)
    if hasattr(loader, "close"):
        loader.close()
    return res


def _shape(batch: dict) -> tuple[int, int, int]:
    """(B, N, M) of a collated batch: one compiled shape of the pmjax train step."""
    return batch["x_valid"].shape[1], batch["x_valid"].shape[2], batch["lane_valid"].shape[2]


def fed_vs_resident(step, resident: dict, feed, steps: int, blocks: int,
                    warmup: int = 1) -> dict:
    """Train steps fed by a loader against steps on one resident batch, in alternating blocks
    of `steps` (same process, same step): the median step time of each and their ratio.
    step(batch): one train step on a host batch, blocked until done; feed: an iterator of the
    loader's batches (the time to hand one over is part of its step); `warmup` untimed steps
    on the resident batch first (the compile)."""
    import statistics

    for _ in range(warmup):
        step(resident)
    times: dict = {"resident": [], "loader": []}
    for _ in range(blocks):
        for kind in ("resident", "loader"):
            for _ in range(steps):
                t0 = time.perf_counter()
                step(resident if kind == "resident" else next(feed))
                times[kind].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {"steps_each": len(times["loader"]), "resident_step_s": med["resident"],
            "loader_step_s": med["loader"], "loader_over_resident": med["loader"] / med["resident"]}


def twin_loader(kind: str, ds, cfg, batch: int, workers: int | None = None, epochs: int = 2,
                step=None, resident: dict | None = None, steps: int = 2,
                blocks: int = 2) -> dict:
    """A twin bench's "loader" report: its own loader (`kind` "grain": pmjax.data.GrainLoader,
    "torch": pmtorch.data.TorchLoader) at `workers` (default data.num_workers) over `ds`:
    samples_per_s (`epochs` epochs after an untimed first), the per-stage ms per sample of
    `pmcore bench loader` and `sample_ms`, their sum over the stages the loader runs
    (sample_stages). With `step` and `resident`: "train_step", fed_vs_resident on the same
    loader's later batches of the resident batch's padded shape (one compiled shape; None when
    none came in 64 epochs)."""
    workers = cfg.data.num_workers if workers is None else int(workers)
    feed_epochs = 64 if step is not None else 0
    loader = _make(kind, ds, cfg, workers, epochs + 1 + feed_epochs, batch)
    try:
        res = {"kind": kind, "workers": workers, "batch": batch, "epochs_timed": epochs,
               **_rate_of(loader, epochs)}
        source = getattr(_scenes(ds, 1)[0], "source", "scenarios")
        stages = _stage_times(ds, cfg, 64, batch)
        res.update(source=source, stage_ms_per_sample=stages,
                   sample_ms=sum(stages[k] for k in sample_stages(source)))
        if step is not None and resident is not None:
            want = _shape(resident)
            feed = (b for e in range(epochs + 1, epochs + 1 + feed_epochs)
                    for b in loader.epoch(e) if _shape(b) == want)
            try:
                # the bench's step has run on the resident batch already: no warm-up
                res["train_step"] = fed_vs_resident(step, resident, feed, steps, blocks, 0)
            except StopIteration:
                res["train_step"] = None
    finally:
        if hasattr(loader, "close"):
            loader.close()
    return res


def train_step_overhead(ds, cfg, workers: int, steps: int, blocks: int = 4) -> dict:
    """pmjax train steps fed by GrainLoader (`workers` processes) against steps on one resident
    batch (fed_vs_resident, blocks of `steps`). The loader's batches of the resident batch's
    padded shape are used (one compile): only the loader's cost differs."""
    import jax

    from pmjax.data import GrainLoader
    from pmjax.model import build_model
    from pmjax.train import Trainer, shard_batch

    loader = GrainLoader(ds, cfg, seed=0, shuffle=True, rank=0, world=1, num_workers=workers,
                         epochs=10_000)
    resident = next(iter(loader.epoch(0)))
    trainer = Trainer(build_model(cfg, seed=0), cfg, len(loader))
    rng = jax.random.key(0, impl="rbg")

    def step(batch):
        trainer.state, metrics = trainer.train_step(trainer.state,
                                                    shard_batch(batch, trainer.mesh), rng)
        jax.block_until_ready(metrics)

    feed = (b for e in range(1, 10_000) for b in loader.epoch(e) if _shape(b) == _shape(resident))
    try:
        return {"workers": workers, **fed_vs_resident(step, resident, feed, steps, blocks)}
    finally:
        loader.close()


def bench_loader(data: str | Path, config: str = "demo", workers: int = 2,
                 batch: int | None = None, epochs: int = 4, rounds: int = 2,
                 loaders=LOADERS, split: str = "train", train_steps: int = 0) -> dict:
    """The figures of the module doc, as a dict (JSON-ready)."""
    import dataclasses

    from pmcore.config import load_config
    from pmcore.dataset import SceneDataset

    cfg = load_config(config)
    if batch:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, batch_size=batch))
    ds = SceneDataset(data, cfg.data, split=split)
    if len(ds) == 0:
        from pmcore.errors import DataError
        raise DataError(f"--data {data}: no {split} scenes")
    res = {"data": str(data), "config": config, "scenes": len(ds), "source": ds.source,
           "batch": cfg.data.batch_size, "workers": workers, "epochs_timed": epochs,
           "cpus": len(os.sched_getaffinity(0)), "load_before": os.getloadavg()[0],
           "stage_ms_per_sample": _stage_times(ds, cfg, 64), "loaders": {}}
    runs: dict = {}
    for _ in range(rounds):
        for kind in loaders:
            for w in sorted({0, 1, workers}):
                runs.setdefault(f"{kind}/{w}", []).append(_rate(kind, ds, cfg, w, epochs))
    for key, rs in runs.items():
        best = max(rs, key=lambda r: r["samples_per_s"])
        res["loaders"][key] = {**best, "all_samples_per_s": [r["samples_per_s"] for r in rs]}
    for kind in loaders:
        one, w = res["loaders"].get(f"{kind}/1"), res["loaders"].get(f"{kind}/{workers}")
        if one and w and workers > 1:
            res["loaders"][f"{kind}/{workers}"]["scaling_vs_1"] = \
                w["samples_per_s"] / one["samples_per_s"] / workers
    if train_steps:
        res["train_step"] = train_step_overhead(ds, cfg, workers, train_steps)
    res["load_after"] = os.getloadavg()[0]
    fastest = max(res["loaders"].items(), key=lambda kv: kv[1]["samples_per_s"])
    res["samples_per_s"] = fastest[1]["samples_per_s"]
    res["fastest"] = fastest[0]
    return res


def format_loader_bench(res: dict) -> str:
    st = res["stage_ms_per_sample"]
    lines = [f"loader bench: {res['scenes']} scenes of {res['data']} ({res['source']}), batch "
             f"{res['batch']}, {res['cpus']} CPUs, load average {res['load_before']:.1f} -> "
             f"{res['load_after']:.1f}",
             "  per sample (ms): " + ", ".join(f"{k} {v:.3f}" for k, v in st.items())]
    for key, r in res["loaders"].items():
        extra = f", {r['scaling_vs_1']:.2f}x linear vs 1 worker" if "scaling_vs_1" in r else ""
        lines.append(f"  {key:<10} {r['samples_per_s']:8.0f} samples/s (first epoch "
                     f"{r['first_epoch_s']:.2f} s{extra})")
    if "train_step" in res:
        t = res["train_step"]
        lines.append(f"  pmjax train step: {t['loader_step_s'] * 1e3:.1f} ms fed by Grain "
                     f"({t['workers']} workers) vs {t['resident_step_s'] * 1e3:.1f} ms on a "
                     f"resident batch: {t['loader_over_resident']:.3f}x")
    lines.append(f"samples_per_s {res['samples_per_s']:.0f} ({res['fastest']})")
    return "\n".join(lines)


def add_loader_parser(sub) -> None:
    p = sub.add_parser("loader", help="samples/s of the loaders and per-stage time per sample",
                       description=__doc__.split("\n\n")[1])
    p.add_argument("--data", type=Path, required=True, help="a `pmcore preprocess` output folder")
    p.add_argument("--workers", type=int, default=2, help="worker processes/threads (default 2)")
    p.add_argument("--batch", type=int, default=None, help="batch size (default: the preset's)")
    p.add_argument("--config", default="demo", help="preset or TOML (default demo)")
    p.add_argument("--epochs", type=int, default=4, help="timed epochs per run (default 4)")
    p.add_argument("--rounds", type=int, default=2, help="interleaved rounds (default 2)")
    p.add_argument("--loaders", default=",".join(LOADERS),
                   help=f"comma-separated subset of {','.join(LOADERS)}")
    p.add_argument("--train-steps", type=int, default=0, metavar="K",
                   help="also time pmjax train steps fed by Grain against a resident batch, "
                        "in alternating blocks of K (compiles the preset's step; default off)")
    p.add_argument("--json", type=Path, default=None, help="write the results as JSON")


def run_loader_bench(args) -> int:
    loaders = tuple(x for x in args.loaders.split(",") if x)
    bad = [x for x in loaders if x not in LOADERS]
    if bad:
        from pmcore.errors import UserError
        raise UserError(f"--loaders: unknown {bad} (choose from {', '.join(LOADERS)})")
    res = bench_loader(args.data, args.config, args.workers, args.batch, args.epochs,
                       args.rounds, loaders, train_steps=args.train_steps)
    print(format_loader_bench(res))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1))
        print(f"wrote {args.json}")
    return 0
