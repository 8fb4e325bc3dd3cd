"""The bench's inputs: the anchor batch of ANCHORS.md (the three labelled AV2 samples repeated
[0, 1, 2, 0, 1, 2, 0, 1]), a batch of widely different scene sizes, synthetic or preprocessed
scenes, and what is measured of them: padding, loader throughput, the padded shapes a run sees.

Shape letters: G sub-scenes, B batch, N agents, M lanes, P lane points, T history, F future.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from pmcore.batching import BatchLoader, collate
from pmcore.config import DataConfig

__all__ = ["SHARED_SAMPLES", "ANCHOR_IDS", "ANCHOR_ORDER", "anchor_samples", "anchor_batch",
           "CycledDataset", "scratch_dir", "anchor_dataset", "wide_samples", "wide_batch",
           "select_batch", "synthetic_dataset", "token_counts", "tokens_padded_fraction",
           "loader_throughput", "shapes_over_steps"]

SHARED_SAMPLES = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2_samples"

# The labelled real samples of ANCHORS.md, in its order, with the split used there.
ANCHOR_IDS = (("00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff", "val"),
              ("0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca", "train"),
              ("0a1e6f0a-1817-4a98-b02e-db8c9327d151", "train"))

ANCHOR_ORDER = (0, 1, 2, 0, 1, 2, 0, 1)


def anchor_samples(cfg: DataConfig, root: str | Path | None = None) -> list[dict]:
    """The three labelled real samples (ANCHORS.md order) as dataset samples (G, N, ...).

    Raises FileNotFoundError naming the folder when ../shared/data/av2_samples is absent.
    """
    from pmcore.dataset import make_subscenes
    from pmcore.ingest import load_scenario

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
    from pmcore.dataset import SceneDataset
    from pmcore.preprocess import preprocess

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
    from pmcore.dataset import SceneDataset
    from pmcore.preprocess import preprocess
    from pmcore.synthetic import write_synthetic

    data = getattr(cfg, "data", cfg)
    root = Path(out_dir) if out_dir is not None else scratch_dir("pm_bench_")
    write_synthetic(root / "raw", num, seed=seed, split="train")
    preprocess(root / "raw", root / "npz", workers=1, cfg=data, progress=False)
    return SceneDataset(root / "npz", data)

def token_counts(batch: dict) -> np.ndarray:
    """(G, B) int: real tokens (valid agents + valid lanes) per sub-scene and scene."""
    return batch["x_key_valid"].sum(-1) + batch["lane_key_valid"].sum(-1)

def tokens_padded_fraction(batch: dict) -> float:
    """Share of the padded token grid G * B * (N + M) that is padding (0 = no padding)."""
    G, B, N = batch["x_key_valid"].shape
    M = batch["lane_key_valid"].shape[-1]
    return float(1.0 - token_counts(batch).sum() / (G * B * (N + M)))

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
    from pmcore.batching import bucket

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
