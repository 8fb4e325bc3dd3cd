"""The twins' CLIs are one definition (pmcore.clispec): the same subcommands, flags and help
texts in `pmjax` and `pmtorch` (the framework's own flags apart), the same errors and exit codes
on bad input, and the same command lines write the same run (pmcore.rundata files, the log
schema of pmcore.trainspec, metric and report keys). The run of both CLIs compiles a pmjax
train step, so it is `heavy` (pmtorch's own train/eval/predict run: test_torch_cli.py)."""

import json
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from pmcore.clispec import COMMANDS
from pmcore.config import load_config
from pmcore.rundata import (LOG_NAME, METRICS_NAME, RUN_OUTPUTS, metrics_table, prepare_data,
                            synthetic_counts, val_summary)
from pmcore.trainspec import TRAIN_ROW

ROOT = Path(__file__).resolve().parents[1]
# the flags a framework needs, and the export flags of each artefact format
OWN = {"pmjax": {"--compile-cache", "--shape"}, "pmtorch": {"--device", "--threads", "--static"}}


def _parsers():
    from pmjax.cli import build_parser as jax_parser
    from pmtorch.cli import build_parser as torch_parser

    return {"pmjax": jax_parser(["stream"]), "pmtorch": torch_parser(["stream"])}


def _options(parser) -> dict[str, dict[str, str]]:
    """{command: {option: help}} of the visible options of each subcommand."""
    import argparse

    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {name: {o: (a.help or "") for a in s._actions for o in a.option_strings
                   if a.help != argparse.SUPPRESS}
            for name, s in sub.choices.items()}


def test_one_definition_of_commands_flags_and_help():
    got = {twin: _options(p) for twin, p in _parsers().items()}
    assert tuple(got["pmjax"]) == tuple(got["pmtorch"]) == COMMANDS
    for cmd in COMMANDS:
        shared = {twin: {o: h for o, h in opts[cmd].items() if o not in OWN[twin]}
                  for twin, opts in got.items()}
        if cmd == "export":   # --out is a folder of jax.export files or one ONNX file
            for s in shared.values():
                s.pop("--out")
        if cmd in ("stream", "export"):   # pmtorch's --json: pmjax writes no report there
            shared["pmtorch"].pop("--json")
        assert shared["pmjax"] == shared["pmtorch"], cmd
    for twin, opts in got.items():
        for cmd in ("train", "eval", "predict"):
            assert {"--config", "--set", "--data", "--synthetic", "--out", "--quiet",
                    "--json"} <= set(opts[cmd]), (twin, cmd)
            assert "--no-progress" not in opts[cmd] and "--checkpoint" not in opts[cmd]
        assert {"--ckpt", "--split"} <= set(opts["eval"]) and "--ckpt" in opts["stream"]


def test_one_command_line_parses_the_same_in_both_twins(capsys):
    line = ["train", "--config", "tiny", "--set", "train.epochs=1", "--synthetic", "4",
            "--out", "runs/x", "--resume", "--quiet"]
    got = {twin: vars(p.parse_args(line)) for twin, p in _parsers().items()}
    for key in ("command", "config", "set", "synthetic", "data", "out", "resume", "overwrite",
                "quiet", "json"):
        assert got["pmjax"][key] == got["pmtorch"][key], key
    assert got["pmjax"]["resume"] is True and got["pmjax"]["data"] is None
    for twin, p in _parsers().items():
        with pytest.raises(SystemExit):   # --resume takes no checkpoint in either twin
            p.parse_args(["train", "--config", "tiny", "--synthetic", "4", "--out", "o",
                          "--resume", "ckpt"])
        capsys.readouterr()
        # the old spellings: hidden aliases with a one-line deprecation
        args = p.parse_args(["eval", "--config", "tiny", "--data", "d", "--out", "o",
                             "--checkpoint", "ck", "--no-progress"])
        assert args.ckpt == "ck" and args.quiet is True
        err = capsys.readouterr().err.splitlines()
        assert err == [f"{twin} eval: warning: --checkpoint is deprecated; use --ckpt",
                       f"{twin} eval: warning: --no-progress is deprecated; use --quiet"]


BAD = [  # (command line, what the one error line names); exit status 2 in both twins
    (["train", "--config", "tiny", "--set", "train.lr=abc", "--synthetic", "2"],
     "--set train.lr=abc"),
    (["train", "--config", "no_such_preset", "--synthetic", "2"], "no_such_preset"),
    (["eval", "--config", "tiny", "--synthetic", "2"], "checkpoint in"),
    (["predict", "--config", "tiny", "--synthetic", "2", "--ckpt", "{tmp}/nothing"],
     "nothing"),
    (["train", "--config", "tiny", "--data", "{tmp}/missing"], "missing: no such directory"),
]


@pytest.mark.parametrize("line,named", BAD)
def test_bad_input_same_error_and_exit_code(line, named, tmp_path, capsys):
    from pmjax.cli import main as pmjax_main
    from pmtorch.cli import main as pmtorch_main

    errors = {}
    for twin, main in (("pmjax", pmjax_main), ("pmtorch", pmtorch_main)):
        out = tmp_path / twin
        argv = [a.replace("{tmp}", str(tmp_path)) for a in line] + ["--out", str(out)]
        assert main(argv) == 2, twin
        err = capsys.readouterr().err
        assert "Traceback" not in err
        (one,) = [x for x in err.splitlines() if ": error: " in x]
        assert one.startswith(f"{twin} {line[0]}: error: ") and named.replace(
            "{tmp}", str(tmp_path)) in one, one
        assert not out.exists(), twin   # refused before anything was written
        errors[twin] = one.replace(str(out), "<out>").replace(twin, "<twin>")
    assert errors["pmjax"] == errors["pmtorch"]


def test_usage_errors_exit_2_in_both_twins(capsys):
    from pmjax.cli import main as pmjax_main
    from pmtorch.cli import main as pmtorch_main

    for main in (pmjax_main, pmtorch_main):
        for argv in (["train", "--config", "tiny", "--synthetic", "0", "--out", "o"],
                     ["train", "--config", "tiny", "--out", "o"],
                     ["eval", "--config", "tiny", "--synthetic", "2", "--out", "o", "--bogus"]):
            with pytest.raises(SystemExit) as e:
                main(argv)
            assert e.value.code == 2, argv
    capsys.readouterr()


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


def _keys(obj):
    """The key structure of a JSON report (values dropped, lists by their first item)."""
    if isinstance(obj, dict):
        return {k: _keys(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_keys(obj[0])] if obj and isinstance(obj[0], dict) else "list"
    return "value"


@pytest.mark.heavy
def test_the_same_command_lines_write_the_same_run(tmp_path, capsys):
    """train (two steps on 4 synthetic scenes), eval, predict and a bad --ckpt through both
    twins: the same files, log rows and keys, metric and report keys, the same exit codes; eval
    of the run's checkpoint gives back the metrics training reported."""
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission
    from pmjax.cli import main as pmjax_main
    from pmtorch.cli import main as pmtorch_main

    runs, printed, reports = {}, {}, {}
    for twin, main in (("pmjax", pmjax_main), ("pmtorch", pmtorch_main)):
        out = tmp_path / twin
        common = ["--config", "tiny", "--synthetic", "4", "--out", str(out), "--quiet"]
        fast = ["--set", "train.epochs=1", "--set", "data.batch_size=2", "--set",
                "train.log_every=1", "--set", "eval.plot_scenes=1"]
        rep = {c: tmp_path / f"{twin}_{c}.json" for c in ("train", "eval", "predict")}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            assert main(["train", *common, *fast, "--json", str(rep["train"])]) == 0, twin
            printed[twin] = capsys.readouterr().out
            assert main(["eval", *common, *fast, "--json", str(rep["eval"])]) == 0, twin
            assert main(["predict", *common, *fast, "--json", str(rep["predict"])]) == 0, twin
            assert main(["eval", *common, *fast, "--ckpt", str(tmp_path / "none")]) == 2, twin
        capsys.readouterr()
        runs[twin] = out
        reports[twin] = {c: json.loads(p.read_text()) for c, p in rep.items()}
        # eval restores the best checkpoint: what training validated last (one validation)
        assert reports[twin]["eval"]["metrics"]["minADE6"] == pytest.approx(
            reports[twin]["train"]["metrics"]["minADE6"], rel=1e-5), twin
        sub = ChallengeSubmission.from_parquet(out / "submission.parquet")
        test_ids = [e["id"] for e in json.loads((out / "data" / "processed" / "index.json")
                                                .read_text())["scenarios"]
                    if e["split"] == "test"]
        assert sorted(sub.predictions) == sorted(test_ids)
    files = {twin: _files(out) for twin, out in runs.items()}
    assert files["pmjax"] == files["pmtorch"]
    top = {f.split("/")[0] for f in files["pmjax"]}
    assert {*RUN_OUTPUTS, "data", "submission.parquet", "eval_val.json"} <= top
    assert sum(f.startswith("plots/scene_") for f in files["pmjax"]) == 1
    for rel in sorted(f for f in files["pmjax"] if f.startswith("data/raw/")):
        assert (runs["pmjax"] / rel).read_bytes() == (runs["pmtorch"] / rel).read_bytes(), rel
    logs = {twin: [json.loads(x) for x in (out / LOG_NAME).read_text().splitlines()]
            for twin, out in runs.items()}
    for twin, rows in logs.items():
        assert [tuple(r) for r in rows if r["split"] == "train"] == [TRAIN_ROW] * 2, twin
    assert sorted(logs["pmjax"][-1]) == sorted(logs["pmtorch"][-1])
    assert [(r["step"], r["split"]) for r in logs["pmjax"]] == [
        (r["step"], r["split"]) for r in logs["pmtorch"]] == [(1, "train"), (2, "train"),
                                                              (2, "val")]
    metrics = {twin: json.loads((out / METRICS_NAME).read_text()) for twin, out in runs.items()}
    assert sorted(metrics["pmjax"]) == sorted(metrics["pmtorch"])
    assert {"minADE6", "minFDE6", "MR6", "val_loss"} <= set(metrics["pmjax"])
    for c in ("train", "eval", "predict"):
        assert _keys(reports["pmjax"][c]) == _keys(reports["pmtorch"][c]), c

    def table_names(text: str) -> list[str]:
        lines = text.splitlines()
        head = next(i for i, x in enumerate(lines) if x.split() == ["metric", "value", "unit"])
        return [x.split()[0] for x in lines[head + 1:] if x.startswith("  ")]

    assert table_names(printed["pmjax"]) == table_names(printed["pmtorch"]) != []
    for twin, text in printed.items():   # --quiet: the results table only
        assert " val after step " not in text and text.startswith(f"{twin} train: validation")
