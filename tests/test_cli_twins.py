"""The twins' CLIs agree on the surface: one command line means the same in `pmjax` and
`pmtorch` (flags, --resume, --data, synthetic splits) and writes the same files (pmcore.rundata).
The run of both CLIs compiles a pmjax train step, so it is `heavy`."""

import json
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from pmcore.config import load_config
from pmcore.rundata import (LOG_NAME, METRICS_NAME, RUN_OUTPUTS, metrics_table, prepare_data,
                            synthetic_counts, val_summary)

ROOT = Path(__file__).resolve().parents[1]


def _parsers():
    from pmjax.cli import _parser
    from pmtorch.cli import build_parser

    return {"pmjax": _parser(["train"]), "pmtorch": build_parser(["train"])}


def test_one_command_line_parses_the_same_in_both_twins():
    line = ["train", "--config", "tiny", "--set", "train.epochs=1", "--synthetic", "4",
            "--out", "runs/x", "--resume", "--no-progress"]
    got = {twin: vars(p.parse_args(line)) for twin, p in _parsers().items()}
    shared = ("config", "set", "synthetic", "data", "out", "resume", "overwrite", "no_progress")
    for key in shared:
        assert got["pmjax"][key] == got["pmtorch"][key], key
    assert got["pmjax"]["resume"] is True and got["pmjax"]["data"] is None
    for twin, p in _parsers().items():
        with pytest.raises(SystemExit):   # --resume takes no checkpoint in either twin
            p.parse_args(["train", "--config", "tiny", "--synthetic", "4", "--out", "o",
                          "--resume", "ckpt", "--no-progress"])
        for flag in ("--ckpt", "--checkpoint"):   # eval and predict take either spelling
            args = p.parse_args(["eval", "--config", "tiny", "--data", "d", "--out", "o",
                                 flag, "ck"])
            assert (getattr(args, "ckpt", None) or getattr(args, "checkpoint", None)) == "ck"


@pytest.mark.parametrize("twin,sub,heavy", [
    ("pmjax", "train", ("torch", "jax", "av2")), ("pmtorch", "train", ("torch", "jax", "av2")),
    ("parity", "check", ("torch", "jax", "av2", "numpy"))])
def test_help_imports_no_framework(twin, sub, heavy):
    """`--help` builds the parser without torch, jax or av2 (seconds of imports; parity's
    without NumPy too)."""
    code = (f"import sys\nfrom {twin}.cli import main\n"
            f"for argv in (['--help'], ['{sub}', '--help']):\n"
            "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
            f"print(sorted(m for m in {heavy!r} if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "[]", (
        f"{twin} --help imported {r.stdout.splitlines()[-1]}: import it inside the command "
        "that needs it")


def test_synthetic_splits_are_written_once_and_follow_n(tmp_path, capsys):
    cfg = load_config("tiny")
    root = prepare_data(tmp_path, None, 4, cfg, progress=False)
    index = json.loads((root / "index.json").read_text())
    splits = [e["split"] for e in index["scenarios"]]
    assert {s: splits.count(s) for s in set(splits)} == synthetic_counts(4) == {
        "train": 4, "val": 1, "test": 1}
    stamp = (root / "index.json").stat().st_mtime_ns
    assert prepare_data(tmp_path, None, 4, cfg, progress=False) == root
    assert (root / "index.json").stat().st_mtime_ns == stamp            # reused
    prepare_data(tmp_path, None, 8, cfg, progress=False)                 # another N: rewritten
    splits = [e["split"] for e in json.loads((root / "index.json").read_text())["scenarios"]]
    assert splits.count("train") == 8 and splits.count("val") == 2 and splits.count("test") == 2
    # the same folder as raw --data: preprocessed once into another --out, splits from folders
    raw_root = prepare_data(tmp_path / "other", str(tmp_path / "data" / "raw"), 0, cfg,
                            progress=False, need=("train", "val"))
    assert raw_root == tmp_path / "other" / "data" / "processed"
    again = json.loads((raw_root / "index.json").read_text())["scenarios"]
    assert sorted((e["id"], e["split"]) for e in again) == sorted(
        (e["id"], e["split"]) for e in json.loads((root / "index.json").read_text())
        ["scenarios"])


def test_summary_line_and_table():
    m = {"minADE6": 5.4213, "minFDE6": 10.96, "MR6": 0.75, "val_loss": 3.5, "minADE1": 7.0,
         "brier_minFDE6_upstream": 11.7}
    line = val_summary("pmjax train", 256, 15, m)
    assert line == ("pmjax train: val after step 256 (epoch 15): minADE6 5.421 m, "
                    "minFDE6 10.960 m, MR6 0.750, val_loss 3.500")
    rows = metrics_table("title", m).splitlines()
    assert rows[0] == "title" and rows[1].split() == ["metric", "value", "unit"]
    assert [r.split()[0] for r in rows[2:]] == ["minADE6", "minFDE6", "MR6", "minADE1",
                                                "val_loss", "brier_minFDE6_upstream"]
    assert rows[2].split() == ["minADE6", "5.4213", "m"] and rows[4].split()[-1] == "-"


def _files(out: Path) -> set[str]:
    """Paths under a run folder, checkpoints/ as one entry (each twin has its own format)."""
    names = set()
    for p in out.rglob("*"):
        rel = p.relative_to(out).as_posix()
        if p.is_file() and not rel.startswith("checkpoints/"):
            names.add(rel)
    return names | ({"checkpoints/"} if (out / "checkpoints").is_dir() else set())


@pytest.mark.heavy
def test_the_same_command_line_writes_the_same_run(tmp_path, capsys):
    from pmjax.cli import main as pmjax_main
    from pmtorch.cli import main as pmtorch_main

    runs, printed = {}, {}
    for twin, main in (("pmjax", pmjax_main), ("pmtorch", pmtorch_main)):
        out = tmp_path / twin
        line = ["train", "--config", "tiny", "--synthetic", "4", "--out", str(out),
                "--no-progress", "--set", "train.epochs=1", "--set", "data.batch_size=2",
                "--set", "train.log_every=1", "--set", "eval.plot_scenes=1"]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            assert main(line) == 0, twin
            printed[twin] = capsys.readouterr().out
            assert main(["predict", *line[1:7], "--no-progress"]) == 0, twin   # the test split
        runs[twin] = out
    files = {twin: _files(out) for twin, out in runs.items()}
    assert files["pmjax"] == files["pmtorch"]
    top = {f.split("/")[0] for f in files["pmjax"]}
    assert {*RUN_OUTPUTS, "data", "submission.parquet"} <= top
    assert sum(f.startswith("plots/scene_") for f in files["pmjax"]) == 1
    # the same synthetic scenes, byte for byte
    for rel in sorted(f for f in files["pmjax"] if f.startswith("data/raw/")):
        assert (runs["pmjax"] / rel).read_bytes() == (runs["pmtorch"] / rel).read_bytes(), rel
    logs = {twin: [json.loads(x) for x in (out / LOG_NAME).read_text().splitlines()]
            for twin, out in runs.items()}
    for split in ("train", "val"):
        keys = {twin: [sorted(r) for r in rows if r["split"] == split]
                for twin, rows in logs.items()}
        assert keys["pmjax"] == keys["pmtorch"] and keys["pmjax"], split
    assert [(r["step"], r["split"]) for r in logs["pmjax"]] == [
        (r["step"], r["split"]) for r in logs["pmtorch"]] == [(1, "train"), (2, "train"),
                                                              (2, "val")]
    metrics = {twin: json.loads((out / METRICS_NAME).read_text()) for twin, out in runs.items()}
    assert sorted(metrics["pmjax"]) == sorted(metrics["pmtorch"])
    assert {"minADE6", "minFDE6", "MR6", "val_loss"} <= set(metrics["pmjax"])

    def table_names(text: str) -> list[str]:
        lines = text.splitlines()
        head = next(i for i, x in enumerate(lines) if x.split() == ["metric", "value", "unit"])
        return [x.split()[0] for x in lines[head + 1:] if x.startswith("  ")]

    assert table_names(printed["pmjax"]) == table_names(printed["pmtorch"]) != []
    for twin, text in printed.items():
        (line,) = [x for x in text.splitlines() if " val after step " in x]
        assert line.startswith(f"{twin} train: val after step 2 (epoch 0): minADE6 ")
