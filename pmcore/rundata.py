"""What both twins' CLIs read and write: the run folder's file names and the scenes behind
`--data` / `--synthetic`.

A run folder (`--out`), the same for `pmjax` and `pmtorch`:
  log.jsonl            one JSON object per line: train rows ("split": "train", "loss", ...) and
                       validation rows ("split": "val", the metrics of `pmcore.metrics`)
  metrics.json         the last validation metrics of `train` (`eval` writes eval_<split>.json)
  config.json          the resolved config of the run
  learning_curve.png   pmcore.viz.plot_learning_curve of log.jsonl
  plots/scene_*.png    pmcore.viz.plot_scene of the first eval.plot_scenes val scenes
  checkpoints/         the twin's own checkpoint format
  data/raw, data/processed   the synthetic scenes, or a raw --data folder preprocessed once

`--data DIR`: a `pmcore preprocess` output (DIR/index.json) is read in place. A raw AV2 folder
(`DIR/<split>/<scenario_id>/scenario_<id>.parquet`) is preprocessed once into
`<out>/data/processed` (a re-run skips the scenes already there); each scene's split is the
folder it lies in. `train` needs train and val scenes: training scenes are never used as
validation, a missing val split is an error.

`--synthetic N`: N train, max(1, N // 4) val and max(1, N // 4) test scenes (pmcore.synthetic,
seeds train.seed, +1, +2), written to `<out>/data/raw` and preprocessed into
`<out>/data/processed`; a later run with the same N and seed reuses them.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from pmcore.errors import DataError

__all__ = ["LOG_NAME", "METRICS_NAME", "CONFIG_NAME", "CURVE_NAME", "RUN_MARKERS",
           "RUN_OUTPUTS", "synthetic_counts", "prepare_data", "processed_dir", "split_dataset",
           "METRIC_UNITS", "val_summary", "metrics_table", "weights_note", "param_table"]

LOG_NAME = "log.jsonl"
METRICS_NAME = "metrics.json"
CONFIG_NAME = "config.json"
CURVE_NAME = "learning_curve.png"
# what makes a folder a run's, and what --overwrite removes (the data cache stays)
RUN_MARKERS = ("checkpoints", LOG_NAME)
RUN_OUTPUTS = ("checkpoints", LOG_NAME, METRICS_NAME, CONFIG_NAME, CURVE_NAME, "plots")
_STAMP = "synthetic.json"


def synthetic_counts(n: int) -> dict[str, int]:
    """Scenes per split of `--synthetic N`."""
    return {"train": n, "val": max(1, n // 4), "test": max(1, n // 4)}


def processed_dir(out: str | Path) -> Path:
    return Path(out) / "data" / "processed"


def _say(progress: bool, text: str) -> None:
    if progress:
        print(text, file=sys.stderr)


def _synthetic(out: Path, n: int, cfg, progress: bool, prog: str) -> Path:
    from pmcore.preprocess import preprocess
    from pmcore.synthetic import write_synthetic

    from pmcore.preprocess import INDEX_VERSION
    from pmcore.samplefile import sample_settings

    raw, proc = out / "data" / "raw", processed_dir(out)
    # the scenes, and what their processed form depends on (rewritten when either changes)
    want = {"seed": int(cfg.train.seed), **synthetic_counts(n), "format": INDEX_VERSION,
            "sample_settings": sample_settings(cfg)}
    stamp = out / "data" / _STAMP
    try:
        have = json.loads(stamp.read_text())
    except (OSError, ValueError):
        have = None
    if have == want and (proc / "index.json").is_file():
        return proc
    for d in (raw, proc):
        if d.exists():
            shutil.rmtree(d)
    _say(progress, f"{prog}: writing {want['train']} train, {want['val']} val and "
                   f"{want['test']} test synthetic scenes to {raw}")
    for i, (split, count) in enumerate(synthetic_counts(n).items()):
        write_synthetic(raw, count, seed=cfg.train.seed + i, split=split)
    summary = preprocess(raw, proc, workers=1, cfg=cfg.data, progress=progress)
    if summary.failed:
        print(f"{prog}: warning: {len(summary.failed)} synthetic scenes failed: "
              f"{summary.failed}", file=sys.stderr)
    stamp.write_text(json.dumps(want) + "\n")
    return proc


def _layout_split(parquet: Path) -> str | None:
    from pmcore.ingest import SPLITS

    name = parquet.parent.parent.name
    return name if name in SPLITS else None


def _raw(root: Path, out: Path, cfg, progress: bool, prog: str, need) -> Path:
    from collections import Counter

    from pmcore.preprocess import find_scenarios, preprocess

    found = find_scenarios(root)
    n = len(found)
    if n == 0:
        raise DataError(f"--data {root}: no index.json and no scenario_*.parquet under it (give a "
                        "`pmcore preprocess` output folder or a raw AV2 folder "
                        "<raw>/<split>/<scenario_id>/scenario_<scenario_id>.parquet)")
    layout = Counter(_layout_split(p) for p in found)
    missing = [s for s in need if not layout[s]]
    if missing and None not in layout:  # every scene's split is known: refuse before any work
        have = ", ".join(f"{c} {s}" for s, c in sorted(layout.items()))
        raise DataError(f"--data {root}: no {' or '.join(missing)} scenes ({have}); the split of "
                        f"a raw AV2 scene is its folder, <raw>/{missing[0]}/<scenario_id>/"
                        "scenario_<scenario_id>.parquet" + (
                            " (train validates on the val split, never on training scenes)"
                            if "val" in missing else ""))
    proc = processed_dir(out)
    _say(progress, f"{prog}: preprocessing the {n} raw AV2 scenarios of {root} into {proc} "
                   "(once: later runs with this --out skip the scenes already there)")
    summary = preprocess(root, proc, workers=1, cfg=cfg.data, progress=progress)
    for f in summary.failed:
        print(f"{prog}: warning: skipped scenario {f['id']}: {f['reason']}", file=sys.stderr)
    if summary.failed and not (summary.done or summary.skipped):
        raise DataError(f"--data {root}: every one of the {n} scenarios failed to preprocess "
                        f"(reasons in {proc / 'failures.json'})")
    return proc


def prepare_data(out: str | Path, data: str | None, synthetic: int, cfg, progress: bool = True,
                 prog: str = "pm", write: bool = True, need=()) -> Path:
    """The folder holding the index.json of these flags (module doc). `need`: the splits the
    command reads; a raw folder whose layout lacks one is refused before preprocessing.
    `write=False` (the processes other than the first of a distributed run) only names the
    folder: the first process writes it."""
    out = Path(out)
    if data is None and not synthetic:
        raise DataError("give --data DIR (preprocessed or raw AV2) or --synthetic N")
    if data is None:
        return _synthetic(out, synthetic, cfg, progress, prog) if write else processed_dir(out)
    root = Path(data)
    if not root.is_dir():
        raise DataError(f"--data {root}: no such directory (give a `pmcore preprocess` output "
                        "folder, a raw AV2 folder, or --synthetic N)")
    if (root / "index.json").is_file():
        return root
    return _raw(root, out, cfg, progress, prog, need) if write else processed_dir(out)


def split_dataset(root: Path, cfg, split: str, why: str = ""):
    """The scenes of one split (pmcore.dataset.SceneDataset), or a DataError that names the
    folder and the layout that gives the split (`why`: what the split is needed for)."""
    from pmcore.dataset import SceneDataset

    ds = SceneDataset(root, cfg.data, split=split)
    if len(ds) == 0:
        raise DataError(f"{root}: no {split} scenes in its index.json{why}: the split of a raw "
                        f"AV2 scene is its folder, <raw>/{split}/<scenario_id>/"
                        f"scenario_<scenario_id>.parquet")
    return ds


# what each metric of pmcore.metrics is, for the printed summaries (the prefix decides)
METRIC_UNITS = (("brier_minFDE", "m"), ("minADE", "m"), ("minFDE", "m"), ("MR", ""),
                ("val_loss", ""))
_SUMMARY_KEYS = ("minADE6", "minFDE6", "MR6", "brier_minFDE6", "minADE1", "minFDE1", "val_loss")


def _unit(name: str) -> str:
    return next((u for prefix, u in METRIC_UNITS if name.startswith(prefix)), "")


def val_summary(prog: str, step: int, epoch: int, metrics: dict) -> str:
    """The one line both twins print after each validation during training."""
    keys = [k for k in ("minADE6", "minFDE6", "MR6", "val_loss") if k in metrics]
    parts = [f"{k} {metrics[k]:.3f}{(' ' + _unit(k)) if _unit(k) else ''}" for k in keys]
    return f"{prog}: val after step {step} (epoch {epoch}): " + ", ".join(parts)


def metrics_table(title: str, metrics: dict) -> str:
    """A labelled table of metrics (name, value, unit), one per line, in a fixed order: the
    final report of `train` and `eval` in both twins."""
    order = {k: i for i, k in enumerate(_SUMMARY_KEYS)}
    names = sorted(metrics, key=lambda k: (order.get(k, len(order)), k))
    width = max([len(n) for n in names] + [6])
    lines = [title, f"  {'metric':<{width}}  {'value':>10}  unit"]
    for n in names:
        v = metrics[n]
        text = f"{v:10.4f}" if isinstance(v, (int, float)) else f"{v!s:>10}"
        lines.append(f"  {n:<{width}}  {text}  {_unit(n) or '-'}")
    return "\n".join(lines)


def weights_note(cfg, ckpt) -> str:
    """What `stream` and `export` say about the weights they run: the checkpoint's, or without
    --ckpt the preset's seeded initial (untrained) weights."""
    if ckpt:
        return f"weights of checkpoint {ckpt}"
    return (f"no --ckpt: the {cfg.name} preset's seeded initial weights (seed {cfg.train.seed}), "
            "untrained")


def param_table(name: str, counts: dict) -> str:
    """`info`'s text in both twins: the totals, then one line per top-level module."""
    lines = [f"{name}: {counts['trainable']:,} trainable, {counts['frozen']:,} frozen"]
    lines += [f"  {k:18s} {v:>12,}" for k, v in counts["modules"].items()]
    return "\n".join(lines)
