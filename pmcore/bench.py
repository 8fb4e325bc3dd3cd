"""Framework-free benchmark helpers shared by `pmjax bench` and `pmtorch bench`.

Timing (warm-up calls, then the median), peak RSS, the anchor batch of ANCHORS.md (the three
labelled AV2 samples repeated [0, 1, 2, 0, 1, 2, 0, 1]), a "widely different sizes" batch,
padding statistics, analytic FLOPs of the LLM block, loader throughput and a NumPy matmul.

Shape letters: G sub-scenes, B batch, N agents, M lanes, P lane points, T history, F future,
S = N + M tokens, H LLM hidden, I LLM intermediate, Dh head dim.
"""

from __future__ import annotations

import atexit
import os
import resource
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .batching import BatchLoader, collate
from .bench_args import add_bench_arguments
from .config import Config, DataConfig, LLMConfig
from .cpu import cpu_info

__all__ = [
    "ANCHOR_IDS", "ANCHOR_ORDER", "SHARED_SAMPLES", "BENCH_KEYS", "time_calls", "peak_rss_mb",
    "anchor_samples", "anchor_batch", "select_batch", "wide_samples", "wide_batch",
    "tokens_padded_fraction",
    "token_counts", "llm_flops", "CycledDataset", "anchor_dataset", "numpy_matmul_gflops", "synthetic_dataset", "loader_throughput",
    "bench_config", "add_bench_arguments", "bench_cli", "write_json_report", "shapes_over_steps",
    "paired_latency", "latency_ms", "paired_against", "scratch_dir", "fit_matmul_size",
    "MATMUL_BUDGET_S",
    "UPSTREAM_TRAIN_SAMPLES_PER_S", "UPSTREAM_MATMUL_GFLOPS_PER_S", "UPSTREAM_TRAIN_PER_MATMUL",
    "UPSTREAM_INFER_MS", "GOAL_TRAIN_OVER_UPSTREAM", "GOAL_LLM_OVER_MATMUL", "GOAL_LATENCY_RATIO",
    "GOAL_LOADER_OVER_TRAIN",
]

SHARED_SAMPLES = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2_samples"
# The labelled real samples of ANCHORS.md, in its order, with the split used there.
ANCHOR_IDS = (("00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff", "val"),
              ("0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca", "train"),
              ("0a1e6f0a-1817-4a98-b02e-db8c9327d151", "train"))
ANCHOR_ORDER = (0, 1, 2, 0, 1, 2, 0, 1)

# Every key a bench report holds (pmjax and pmtorch alike).
BENCH_KEYS = ("train_samples_per_s", "infer_ms_p50", "stream_step_ms_p50", "compile_s",
              "peak_rss_mb", "llm_gflops_per_s", "matmul_gflops_per_s", "tokens_padded_fraction",
              "loader_samples_per_s")

# Upstream anchors (ANCHORS.md, this machine kind): RealMotion_pangu trains at 2.29 samples/s
# on the anchor batch B = 8 while torch's fp32 2048^3 matmul runs at 201 GFLOP/s; inference at
# B = 1 (00a0ec58, three frames) takes 219 ms for RealMotion_pangu and 114 ms for RealMotion.
UPSTREAM_TRAIN_SAMPLES_PER_S = 2.29
UPSTREAM_MATMUL_GFLOPS_PER_S = 201.0
UPSTREAM_TRAIN_PER_MATMUL = UPSTREAM_TRAIN_SAMPLES_PER_S / UPSTREAM_MATMUL_GFLOPS_PER_S  # U
UPSTREAM_INFER_MS = {"pangumotion": 219.0, "realmotion": 114.0}
# Issue 6 goals: train_samples_per_s / torch fp32 matmul GFLOP/s, as a multiple of U, per twin
# and LLM compute dtype; the LLM block's share of its framework's matmul rate for its dtype;
# PanguMotion / RealMotion inference latency (same twin); loader / train step throughput.
GOAL_TRAIN_OVER_UPSTREAM = {("jax", "float32"): 1.3, ("torch", "float32"): 1.2,
                            ("torch", "bfloat16"): 3.0}
GOAL_LLM_OVER_MATMUL = 0.7
GOAL_LATENCY_RATIO = 1.25
GOAL_LOADER_OVER_TRAIN = 5.0


def bench_config(cfg: Config) -> Config:
    """cfg with random frozen weights allowed when no weights file is named (benchmarks only)."""
    import dataclasses

    if cfg.llm.enabled and not cfg.llm.weights:
        cfg = cfg.replace(llm=dataclasses.replace(cfg.llm, weights="random", allow_random=True))
    return cfg


def time_calls(fn: Callable[[], object], repeat: int, warmup: int = 2) -> dict:
    """Calls fn `warmup` times untimed, then `repeat` times; fn must block until done.

    Returns {"median_s", "min_s", "times_s"} (wall clock, time.perf_counter).
    """
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "times_s": times}


def paired_latency(a: tuple[Callable, Callable], b: tuple[Callable, Callable], repeat: int,
                   warmup: int = 2, clock: Callable[[], float] = time.perf_counter) -> dict:
    """A model's (clip, stream step) and its counterpart's, timed interleaved in one process.

    Every call blocks until done. For each of the clip and the stream step: `warmup` untimed
    calls of each, then `repeat` pairs in the order A B, B A, A B, ... (no side always first),
    so that both see the same phase of a noisy machine. Returns the medians of each side and the
    median of the per-pair ratios A / B: {"infer_ms_p50", "baseline_infer_ms_p50",
    "latency_ratio_p50", "stream_step_ms_p50", "baseline_stream_step_ms_p50",
    "stream_latency_ratio_p50", "pairs"}.
    """
    pairs = max(1, repeat)
    out = {"pairs": pairs}
    for i, (name, ratio) in enumerate((("infer_ms_p50", "latency_ratio_p50"),
                                       ("stream_step_ms_p50", "stream_latency_ratio_p50"))):
        fa, fb = a[i], b[i]
        for _ in range(warmup):
            fa()
            fb()
        ta, tb = [], []
        for k in range(pairs):
            for f, acc in (((fa, ta), (fb, tb)) if k % 2 == 0 else ((fb, tb), (fa, ta))):
                t0 = clock()
                f()
                acc.append(clock() - t0)
        out[name] = statistics.median(ta) * 1e3
        out[f"baseline_{name}"] = statistics.median(tb) * 1e3
        out[ratio] = statistics.median(x / y for x, y in zip(ta, tb))
    return out


def latency_ms(fns: tuple[Callable, Callable], repeat: int) -> tuple[float, float]:
    """(clip ms, stream step ms): the medians of a twin's `_latency_fns` pair, timed apart."""
    return (time_calls(fns[0], repeat)["median_s"] * 1e3,
            time_calls(fns[1], repeat)["median_s"] * 1e3)


def paired_against(model, base_cfg: Config, arrays: dict, repeat: int, build_model,
                   latency_fns) -> dict:
    """`paired_latency` of `model` against a model that a twin's `build_model` makes from
    `base_cfg` (seed 0), both through the twin's `latency_fns(model, arrays)`."""
    base = build_model(bench_config(base_cfg), seed=0)
    out = paired_latency(latency_fns(model, arrays), latency_fns(base, arrays), repeat)
    return {"config": base_cfg.name, **out}


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (MiB; Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def anchor_samples(cfg: DataConfig, root: str | Path | None = None) -> list[dict]:
    """The three labelled real samples (ANCHORS.md order) as dataset samples (G, N, ...).

    Raises FileNotFoundError naming the folder when ../shared/data/av2_samples is absent.
    """
    from .dataset import make_subscenes
    from .ingest import load_scenario

    cfg = getattr(cfg, "data", cfg)
    root = Path(root) if root is not None else SHARED_SAMPLES
    out = []
    for sid, split in ANCHOR_IDS:
        d = root / sid
        if not d.is_dir():
            raise FileNotFoundError(f"anchor sample {d} not found (the real AV2 samples live in "
                                    "../shared/data/av2_samples)")
        out.append(make_subscenes(load_scenario(d, split=split, cfg=cfg), cfg))
    return out


def anchor_batch(cfg, batch: int = 8, root: str | Path | None = None) -> dict:
    """The anchor batch: samples [0, 1, 2, 0, 1, 2, 0, 1][:batch] (cycled beyond 8), collated."""
    samples = anchor_samples(cfg, root)
    return collate([samples[i % 3] for i in range(batch)], getattr(cfg, "data", cfg))


class CycledDataset:
    """A view of `dataset` whose item i is dataset[order[i % len(order)]], `length` items."""

    def __init__(self, dataset, order, length: int):
        self.dataset, self.order, self.length = dataset, list(order), int(length)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> dict:
        return self.dataset[self.order[i % len(self.order)]]


def scratch_dir(prefix: str) -> Path:
    """A new temporary folder that is removed when the process exits (the datasets read from
    it lazily, so it must outlive the call that made it)."""
    path = Path(tempfile.mkdtemp(prefix=prefix))
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


def anchor_dataset(cfg, length: int = 160, root: str | Path | None = None,
                   out_dir: str | Path | None = None) -> CycledDataset:
    """The three anchor scenarios preprocessed to .npz (by default in a scratch_dir) and read
    back through SceneDataset, cycled in ANCHOR_ORDER to `length` items (for loader timing)."""
    from .dataset import SceneDataset
    from .preprocess import preprocess

    data = getattr(cfg, "data", cfg)
    src = Path(root) if root is not None else SHARED_SAMPLES
    work = Path(out_dir) if out_dir is not None else scratch_dir("pm_anchor_")
    raw = work / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    for sid, _ in ANCHOR_IDS:
        if not (src / sid).is_dir():
            raise FileNotFoundError(f"anchor sample {src / sid} not found")
        (raw / sid).mkdir(exist_ok=True)
        for f in (src / sid).iterdir():       # file links: rglob does not enter linked folders
            if not (raw / sid / f.name).exists():
                (raw / sid / f.name).symlink_to(f.resolve())
    preprocess(raw, work / "npz", workers=1, cfg=data, progress=False, split="train")
    ds = SceneDataset(work / "npz", data)
    pos = {Path(ds.path(i)).stem: i for i in range(len(ds))}
    ids = [sid for sid, _ in ANCHOR_IDS]
    by_id = [next(i for stem, i in pos.items() if sid in stem) for sid in ids]
    return CycledDataset(ds, [by_id[k] for k in ANCHOR_ORDER], length)


def _wide_sample(rng: np.random.Generator, cfg: DataConfig, n: int, m: int, g_count: int) -> dict:
    """One synthetic sample with n agents and m lanes (every agent and lane real)."""
    T, F, P = cfg.history_steps, cfg.future_steps, cfg.lane_points
    G = g_count
    heading = rng.uniform(-np.pi, np.pi, (G, n, 1))
    speed = rng.uniform(0.0, 15.0, (G, n, 1))
    step = cfg.step_seconds * speed * np.concatenate([np.cos(heading), np.sin(heading)], -1)
    start = rng.uniform(-60, 60, (G, n, 1, 2))
    t = np.arange(T + F)[None, None, :, None]
    pos = (start + t * step[:, :, None, :]).astype(np.float32)            # (G, n, T+F, 2)
    ctr = pos[:, :, T - 1]                                                # (G, n, 2)
    valid = np.ones((G, n, T), bool)
    diff = np.zeros((G, n, T, 2), np.float32)
    diff[:, :, 1:] = pos[:, :, 1:T] - pos[:, :, :T - 1]
    lane_start = rng.uniform(-100, 100, (G, m, 1, 2))
    lane_dir = rng.uniform(-np.pi, np.pi, (G, m, 1))
    u = np.concatenate([np.cos(lane_dir), np.sin(lane_dir)], -1)[:, :, None]
    lanes = (lane_start + np.arange(P)[None, None, :, None] * u).astype(np.float32)  # (G, m, P, 2)
    a, b = P // 2 - 1, P // 2
    return {
        "x_positions": pos[:, :, :T],
        "x_positions_diff": diff,
        "x_velocity_diff": np.zeros((G, n, T), np.float32),
        "x_angles": np.broadcast_to(heading, (G, n, T)).astype(np.float32),
        "x_valid": valid,
        "x_key_valid": valid.any(-1),
        "x_centers": ctr.astype(np.float32),
        "x_type": rng.integers(0, 3, (G, n)).astype(np.int32),
        "lane_positions": lanes,
        "lane_centers": ((lanes[:, :, a] + lanes[:, :, b]) / 2).astype(np.float32),
        "lane_angles": np.broadcast_to(lane_dir[..., 0], (G, m)).astype(np.float32),
        "lane_valid": np.ones((G, m, P), bool),
        "lane_key_valid": np.ones((G, m), bool),
        "origin": rng.uniform(-1000, 1000, (G, 2)).astype(np.float32),
        "theta": rng.uniform(-np.pi, np.pi, G).astype(np.float32),
        "timestamp": (np.asarray(cfg.split_points, np.float32) * cfg.step_seconds)[:G],
        "target": (pos[:, :, T:] - ctr[:, :, None]).astype(np.float32),
        "target_valid": np.ones((G, n, F), bool),
        "scenario_id": f"wide-{n}-{m}", "focal_track_id": "0", "city": "synthetic",
        "split": "train",
    }


def wide_samples(cfg, batch: int = 8, seed: int = 0) -> list[dict]:
    """`batch` samples of widely different sizes: N = 10 .. 80 agents, M = 40 .. 200 lanes
    (evenly spaced, N ascending, M descending so that no sample is the largest in both)."""
    cfg = getattr(cfg, "data", cfg)
    rng = np.random.default_rng(seed)
    ns = np.linspace(10, 80, batch).round().astype(int)
    ms = np.linspace(200, 40, batch).round().astype(int)
    return [_wide_sample(rng, cfg, int(n), int(m), cfg.num_frames) for n, m in zip(ns, ms)]


def wide_batch(cfg, batch: int = 8, seed: int = 0) -> dict:
    """wide_samples collated to one (G, B, ...) batch (N and M padded to their buckets)."""
    return collate(wide_samples(cfg, batch, seed), getattr(cfg, "data", cfg))


def token_counts(batch: dict) -> np.ndarray:
    """(G, B) int: real tokens (valid agents + valid lanes) per sub-scene and scene."""
    return batch["x_key_valid"].sum(-1) + batch["lane_key_valid"].sum(-1)


def tokens_padded_fraction(batch: dict) -> float:
    """Share of the padded token grid G * B * (N + M) that is padding (0 = no padding)."""
    G, B, N = batch["x_key_valid"].shape
    M = batch["lane_key_valid"].shape[-1]
    return float(1.0 - token_counts(batch).sum() / (G * B * (N + M)))


def llm_flops(cfg: LLMConfig, tokens: int, attn_pairs: int) -> float:
    """Analytic FLOPs of one forward of the LLM block (all layers; 2 per multiply-add).

    tokens: token rows pushed through the projections and the MLP; attn_pairs: (query, key)
    pairs scored (B * S * S padded, sum of S_b^2 for per-scene attention, T * T packed).
    Norms, softmax and bias adds are not counted (under 0.1 %).
    """
    H, I, Dh = cfg.hidden_size, cfg.intermediate_size, cfg.head_dim
    q, kv = cfg.num_heads * Dh, cfg.num_kv_heads * Dh
    per_token = 2 * H * (q + 2 * kv) + 2 * q * H + 3 * 2 * H * I
    per_pair = 2 * 2 * q                                     # q k^T and p v, every head
    return float(len(cfg.layers) * (per_token * tokens + per_pair * attn_pairs))


# Seconds the timed calls of one matmul reading may take: on a CPU without native bfloat16
# torch.mm in bfloat16 runs at ~1 GFLOP/s (seventh session, AMD EPYC with AVX2 only), and
# 13 calls of 2048^3 would have taken minutes.
MATMUL_BUDGET_S = 20.0


def fit_matmul_size(n: int, seconds: Callable[[int], float], calls: int,
                    budget_s: float = MATMUL_BUDGET_S, smallest: int = 256) -> int:
    """The largest of n, n/2, n/4, ... (not below `smallest`) whose `calls` (n, n) products are
    expected to fit in `budget_s`, judged from `seconds(smallest)` (one product, after one
    untimed call) and cubic growth. On any machine with fast kernels this is n itself."""
    seconds(smallest)
    per = seconds(smallest)
    while n > smallest and calls * per * (n / smallest) ** 3 > budget_s:
        n //= 2
    return max(n, smallest)


def numpy_matmul_gflops(n: int = 2048, repeat: int = 5) -> float:
    """fp32 (n, n) @ (n, n) with NumPy's BLAS: GFLOP/s of the median call."""
    rng = np.random.default_rng(0)
    a = rng.random((n, n), dtype=np.float32)
    b = rng.random((n, n), dtype=np.float32)
    t = time_calls(lambda: a @ b, repeat, warmup=2)["median_s"]
    return 2.0 * n ** 3 / t / 1e9


def select_batch(cfg, batch: int, data=None, synthetic=None) -> tuple[dict, object, str]:
    """The bench's train batch: (collated batch, dataset for the loader timing, source label).

    data: a folder of preprocessed scenes (index.json), "anchor" (the default: the anchor
    batch of ANCHORS.md) or "wide" (`wide_batch`: 10 to 80 agents, 40 to 200 lanes, for the
    padded-vs-packed comparison; the loader is timed on the anchor scenes); synthetic: N
    synthetic scenes.
    """
    if data == "wide":
        return wide_batch(cfg, batch), anchor_dataset(cfg), "wide"
    if data and data != "anchor":
        from pmcore.dataset import SceneDataset

        ds, label = SceneDataset(data, cfg.data), f"data:{data}"
    elif synthetic:
        ds, label = synthetic_dataset(cfg, int(synthetic)), f"synthetic:{synthetic}"
    else:
        return anchor_batch(cfg, batch), anchor_dataset(cfg), "anchor"
    return collate([ds[i % len(ds)] for i in range(batch)], cfg.data), ds, label


def synthetic_dataset(cfg, num: int, out_dir: str | Path | None = None, seed: int = 0):
    """`num` synthetic AV2 scenes written (pmcore.synthetic), preprocessed, as a SceneDataset.

    out_dir: where to put them (default: a new temporary folder, removed when the process exits).
    """
    from .dataset import SceneDataset
    from .preprocess import preprocess
    from .synthetic import write_synthetic

    data = getattr(cfg, "data", cfg)
    root = Path(out_dir) if out_dir is not None else scratch_dir("pm_bench_")
    write_synthetic(root / "raw", num, seed=seed, split="train")
    preprocess(root / "raw", root / "npz", workers=1, cfg=data, progress=False)
    return SceneDataset(root / "npz", data)


def loader_throughput(dataset, cfg, batch: int, max_batches: int = 20,
                      num_workers: int | None = None) -> dict:
    """Samples per second of BatchLoader (read .npz, sub-scenes, collate), one pass.

    Returns {"samples_per_s", "batches", "shapes": sorted padded (N, M) shapes seen}.
    """
    data = getattr(cfg, "data", cfg)
    loader = BatchLoader(dataset, data, batch_size=batch, shuffle=True, seed=0,
                         num_workers=num_workers)
    n = 0
    shapes = set()
    t0 = time.perf_counter()
    for i, b in enumerate(loader.epoch(0)):
        n += b["x_key_valid"].shape[1]
        shapes.add((b["x_key_valid"].shape[2], b["lane_key_valid"].shape[2]))
        if i + 1 >= max_batches:
            break
    dt = time.perf_counter() - t0
    return {"samples_per_s": n / dt if dt > 0 else float("inf"), "batches": i + 1,
            "shapes": sorted(shapes)}


def shapes_over_steps(dataset, cfg, batch: int, steps: int = 200, seed: int = 0) -> dict:
    """Padded (N, M) shapes of the first `steps` shuffled training batches (epochs as needed).

    Returns {"steps", "shapes": distinct shapes seen, "grid": the bucket grid that the data's
    largest scene allows (ceil(max N / agent_bucket) * ceil(max M / lane_bucket))}. A jitted
    step compiles once per distinct shape, so "shapes" is what JAX compiles.
    """
    from .batching import bucket

    data = getattr(cfg, "data", cfg)
    loader = BatchLoader(dataset, data, batch_size=batch, shuffle=True, seed=seed,
                         drop_last=len(dataset) >= batch)
    sizes = dataset.sizes(exact=True)
    seen: set = set()
    done, epoch = 0, 0
    while done < steps:
        for idx in loader.indices(epoch)[: steps - done]:
            n, m = sizes[np.asarray(idx)].max(0)
            seen.add((bucket(n, data.agent_bucket), bucket(m, data.lane_bucket)))
            done += 1
        epoch += 1
    nmax, mmax = sizes.max(0)
    grid = (bucket(nmax, data.agent_bucket) // data.agent_bucket) * \
        (bucket(mmax, data.lane_bucket) // data.lane_bucket)
    return {"steps": done, "shapes": len(seen), "grid": int(grid),
            "seen": sorted((int(a), int(b)) for a, b in seen)}


def run_metadata(cfg: Config, batch: int, steps: int, source: str, arrays: dict,
                 load_start: float, t_start: float) -> dict:
    """The report keys both twins' benches share: what ran, on which padded shape, on which CPU
    (pmcore.cpu.cpu_info: its figures compare with another run's only on the same kind of CPU),
    under which machine load, and for how long (wall clock since `t_start`)."""
    meta = {
        "config": cfg.name, "llm_kind": cfg.llm.kind, "compute_dtype": cfg.llm.compute_dtype,
        "pack_tokens": cfg.llm.pack_tokens, "pack_encoders": cfg.model.pack_encoders,
        "batch": batch, "steps": steps, "source": source,
        "shape_GBNM": list(arrays["x_key_valid"].shape) + [arrays["lane_key_valid"].shape[-1]],
        "loadavg_1m_start": load_start, "loadavg_1m_end": os.getloadavg()[0],
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t_start)),
        "wall_s": time.time() - t_start,
        "cpu": cpu_info(),
    }
    if not cfg.llm.enabled:
        meta["llm_note"] = "llm.kind = none: no LLM block"
    return meta


def bench_cli(args, run_bench) -> int:
    """Runs a twin's run_bench from parsed add_bench_arguments flags; prints a summary, writes
    --json. Returns the exit status (2 with the reason on stderr for a missing input)."""
    import dataclasses
    import sys

    from .config import load_config

    cfg = load_config(args.config, args.set)
    extra = {"quick": True} if getattr(args, "quick", False) else {}
    if getattr(args, "threads", 0):
        extra["threads"] = args.threads
    if getattr(args, "latency_baseline", None):
        base = load_config(args.latency_baseline, args.latency_baseline_set)
        if base.data != cfg.data:
            diff = [f.name for f in dataclasses.fields(cfg.data)
                    if getattr(cfg.data, f.name) != getattr(base.data, f.name)]
            print(f"bench: error: --latency-baseline {args.latency_baseline}: data.{', data.'.join(diff)} "
                  f"differ from --config {args.config}'s; both clips must read the same scenes",
                  file=sys.stderr)
            return 2
        extra["latency_baseline"] = base
    try:
        report = run_bench(cfg, batch=args.batch, steps=args.steps, data=args.data,
                           synthetic=args.synthetic, **extra)
    except FileNotFoundError as e:
        print(f"bench: error: {e} (pass --data DIR or --synthetic N)", file=sys.stderr)
        return 2
    for k in BENCH_KEYS:
        v = report.get(k)
        print(f"{k:24s} {v:.4g}" if isinstance(v, float) else f"{k:24s} {v}")
    paired = report.get("paired_latency")
    if paired:
        print(f"paired with {paired['config']}: clip {paired['infer_ms_p50']:.1f} vs "
              f"{paired['baseline_infer_ms_p50']:.1f} ms (ratio {paired['latency_ratio_p50']:.3g}), "
              f"stream step {paired['stream_step_ms_p50']:.1f} vs "
              f"{paired['baseline_stream_step_ms_p50']:.1f} ms "
              f"(ratio {paired['stream_latency_ratio_p50']:.3g}), {paired['pairs']} pairs")
    write_json_report(report, args.json)
    return 0


def write_json_report(report: dict, where) -> None:
    """--json: None (nothing), "-" (stdout) or a file path (parents created)."""
    import json

    if where is None:
        return
    text = json.dumps(report, indent=1, default=str)
    if where == "-":
        print(text)
    else:
        Path(where).parent.mkdir(parents=True, exist_ok=True)
        Path(where).write_text(text + "\n")
