"""Preprocess a raw AV2 tree into one `.npz` per scenario, an index and a failure list.

Layout written under `out_dir`:
  <split>/<scenario_id>.npz   contract.SCENARIO_FIELDS arrays (np.savez; strings as unicode
                              arrays), readable with allow_pickle=False (`load_npz`).
  <split>/<scenario_id>.pms   the scenario's built sample (make_subscenes with the run's data
                              settings; pmcore.samplefile), what SceneDataset reads.
  index.json                  {"version", "lane_points", "total_steps", "fields",
                              "sample_version", "sample_settings",
                              "scenarios": [{"id", "split", "num_actors", "num_lanes",
                              "path" (relative to out_dir), "sample" (its .pms), "N", "M"
                              (the sample's agent and lane counts), "repairs" (only when
                              ingest dropped or resampled data: IngestReport counts)}]}
  failures.json               [{"id", "path", "reason"}] of this run.

Every scenario is independent: a failure is recorded and the run goes on. Files are written to a
temporary name and renamed, so an existing `.npz` is always complete and a re-run skips it.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import time
import zipfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pmcore.config import DataConfig
from pmcore.contract import SCENARIO_FIELDS, ContractError, validate_sample, validate_scenario
from pmcore.errors import DataError
from pmcore.ingest import SPLITS, ScenarioError, ingest_scenario
from pmcore.samplefile import SAMPLE_VERSION, SUFFIX, sample_settings, write_sample

__all__ = ["Summary", "preprocess", "find_scenarios", "load_npz", "save_npz", "read_index",
           "scenario_entry", "write_index", "INDEX_VERSION"]

# 2: every scenario's built sample (.pms) beside its .npz; a tree of version 1 is refused by
# SceneDataset with "re-run pmcore preprocess" (which adds the samples in place)
INDEX_VERSION = 2


@dataclasses.dataclass
class Summary:
    """Outcome of one `preprocess` run.

    Attributes:
      done: ids written in this run.
      skipped: ids whose `.npz` already existed.
      failed: {"id", "path", "reason"} per failed scenario.
      repairs: id -> IngestReport fields, for scenarios where ingest dropped or resampled data.
      seconds: wall time of the run.
      out_dir: where the files are.
    """

    done: list[str] = dataclasses.field(default_factory=list)
    skipped: list[str] = dataclasses.field(default_factory=list)
    failed: list[dict] = dataclasses.field(default_factory=list)
    repairs: dict[str, dict] = dataclasses.field(default_factory=dict)
    seconds: float = 0.0
    out_dir: str = ""

    @property
    def total(self) -> int:
        return len(self.done) + len(self.skipped) + len(self.failed)


def find_scenarios(raw_dir: str | Path) -> list[Path]:
    """All `scenario_*.parquet` files under raw_dir, sorted."""
    return sorted(Path(raw_dir).glob("**/scenario_*.parquet"))


def _sid(parquet: Path) -> str:
    return parquet.stem.rsplit("_", 1)[-1]


def save_npz(path: str | Path, scenario: dict) -> None:
    """Writes a scenario dict atomically (tmp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **scenario)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def load_npz(path: str | Path) -> dict:
    """A preprocessed scenario, read with allow_pickle=False and validated (SCENARIO_FIELDS)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise ContractError(f"{path}: not a readable scenario .npz: {type(e).__name__}: {e}") from e
    validate_scenario(d, where=str(path))
    return d


def _existing(out_dir: Path, sid: str) -> Path | None:
    for split in SPLITS:
        p = out_dir / split / f"{sid}.npz"
        if p.exists():
            return p
    return None


def scenario_entry(out_dir: Path, path: Path, d: dict, cfg: DataConfig) -> dict:
    """The index row of a scenario, after writing its sample (.pms) beside `path`."""
    from pmcore.dataset import make_subscenes

    sample = make_subscenes(d, cfg)
    dims = validate_sample(sample, where=str(path))
    spath = path.with_suffix(SUFFIX)
    write_sample(spath, sample)
    return {"id": str(d["scenario_id"]), "split": str(d["split"]),
            "num_actors": int(d["x_attr"].shape[0]), "num_lanes": int(d["lane_attr"].shape[0]),
            "path": path.relative_to(out_dir).as_posix(),
            "sample": spath.relative_to(out_dir).as_posix(), "N": dims["N"], "M": dims["M"]}


def _process_one(args: tuple[str, str, DataConfig, str | None]) -> dict:
    """Worker (top level, spawn-safe): one parquet -> one `.npz`; never raises."""
    parquet, out_dir, cfg, split = Path(args[0]), Path(args[1]), args[2], args[3]
    sid = _sid(parquet)
    try:
        d, report = ingest_scenario(parquet, split=split, cfg=cfg)
        path = out_dir / str(d["split"]) / f"{sid}.npz"
        save_npz(path, d)
        rep = {k: v for k, v in dataclasses.asdict(report).items() if v}
        entry = scenario_entry(out_dir, path, d, cfg)
        if rep:
            entry["repairs"] = rep
        return {"status": "done", "id": sid, "entry": entry, "repairs": rep}
    except ScenarioError as e:
        reason = e.reason
    except Exception as e:  # noqa: BLE001 - one scenario must never stop the run
        reason = f"{type(e).__name__}: {e}"
    return {"status": "failed", "id": sid, "path": str(parquet), "reason": reason}


def read_index(out_dir: str | Path) -> dict:
    """The index.json of a preprocessed tree."""
    p = Path(out_dir) / "index.json"
    if not p.exists():
        raise FileNotFoundError(f"{p} does not exist; run `pmcore preprocess` first")
    return json.loads(p.read_text())


def write_index(out_dir: str | Path, entries, cfg: DataConfig) -> None:
    """Writes out_dir/index.json for these scenario_entry rows (sorted by split and id)."""
    _write_json(Path(out_dir) / "index.json", {
        "version": INDEX_VERSION, "lane_points": cfg.lane_points, "total_steps": cfg.total_steps,
        "fields": sorted(SCENARIO_FIELDS), "sample_version": SAMPLE_VERSION,
        "sample_settings": sample_settings(cfg),
        "scenarios": sorted(entries, key=lambda e: (e["split"], e["id"]))})


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def _check_settings(out_dir: Path, cfg: DataConfig) -> dict[str, dict]:
    """Index entries of an earlier run whose samples are current (built by this sample format
    with these settings; the others are rebuilt from their .npz); refuses an out_dir made with
    other ingest settings."""
    if not (out_dir / "index.json").exists():
        return {}
    old = read_index(out_dir)
    for key in ("lane_points", "total_steps"):
        if old.get(key) != getattr(cfg, key):
            raise ValueError(f"{out_dir}/index.json was written with {key}={old.get(key)}, "
                             f"but the config has {getattr(cfg, key)}; use a new --out")
    if old.get("sample_version") != SAMPLE_VERSION or \
            old.get("sample_settings") != sample_settings(cfg):
        return {}
    return {e["id"]: e for e in old.get("scenarios", []) if "sample" in e}


def preprocess(raw_dir: str | Path, out_dir: str | Path, workers: int = 1,
               cfg: DataConfig | None = None, progress: bool = True,
               split: str | None = None) -> Summary:
    """Ingests every `**/scenario_*.parquet` under raw_dir into out_dir (see module doc).

    workers > 1 runs a spawn process pool; workers <= 1 runs in this process. `split` is the
    fallback for scenarios outside a `<split>/<id>/` layout (see ingest.load_scenario).
    """
    t0 = time.perf_counter()
    cfg = cfg or DataConfig()
    raw_dir, out_dir = Path(raw_dir), Path(out_dir)
    if not raw_dir.is_dir():
        raise FileNotFoundError(f"raw directory {raw_dir} does not exist")
    _check_writable(out_dir)
    old = _check_settings(out_dir, cfg)
    summary = Summary(out_dir=str(out_dir))
    entries: dict[str, dict] = {}
    todo = []
    for parquet in find_scenarios(raw_dir):
        sid = _sid(parquet)
        done = _existing(out_dir, sid)
        if done is None:
            todo.append((str(parquet), str(out_dir), cfg, split))
            continue
        summary.skipped.append(sid)
        entry = old.get(sid)
        if entry is None or entry["path"] != done.relative_to(out_dir).as_posix() or \
                not (out_dir / entry["sample"]).is_file():
            entry = scenario_entry(out_dir, done, load_npz(done), cfg)
        entries[sid] = entry

    bar = tqdm(total=len(todo), desc="preprocess", unit="scn", disable=not progress or not todo)
    if workers > 1 and len(todo) > 1:
        with mp.get_context("spawn").Pool(min(workers, len(todo))) as pool:
            results = list(_track(pool.imap_unordered(_process_one, todo, chunksize=4), bar))
    else:
        results = list(_track(map(_process_one, todo), bar))
    bar.close()
    for r in results:
        if r["status"] == "done":
            summary.done.append(r["id"])
            entries[r["id"]] = r["entry"]
            if r["repairs"]:
                summary.repairs[r["id"]] = r["repairs"]
        else:
            summary.failed.append({k: r[k] for k in ("id", "path", "reason")})
    summary.done.sort()
    summary.failed.sort(key=lambda f: f["id"])
    write_index(out_dir, entries.values(), cfg)
    _write_json(out_dir / "failures.json", summary.failed)
    summary.seconds = time.perf_counter() - t0
    return summary


def _check_writable(out_dir: Path) -> None:
    """Refuses an output folder that cannot be created or written, before any work."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / f".write_probe.{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise DataError(f"cannot write to {out_dir} ({e.strerror or e}): choose a writable "
                        "output folder or fix its permissions") from None


def _track(results, bar):
    for r in results:
        bar.update(1)
        yield r
