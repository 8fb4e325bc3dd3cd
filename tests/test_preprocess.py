"""pmcore.preprocess on a raw tree of good synthetic scenes mixed with broken ones."""

import json
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from pmcore.contract import ContractError
from pmcore.ingest import load_scenario
from pmcore.preprocess import load_npz, preprocess, read_index
from pmcore.synthetic import write_synthetic


def _files(d: Path):
    return d / f"scenario_{d.name}.parquet", d / f"log_map_archive_{d.name}.json"


def _edit_map(d: Path, fn):
    path = _files(d)[1]
    m = json.loads(path.read_text())
    fn(m)
    path.write_text(json.dumps(m))


def _no_focal(d):
    pqf = _files(d)[0]
    t = pq.read_table(pqf)
    cat = pc.if_else(pc.equal(t["object_category"], 3), 2, t["object_category"])
    pq.write_table(t.set_column(t.schema.get_field_index("object_category"), "object_category",
                                cat.cast("int64")), pqf)


def _nan_rows(d):
    """NaN in 3 rows and inf in 2 rows of non-focal tracks; returns (track_id, timestep) set."""
    pqf = _files(d)[0]
    df = pq.read_table(pqf).to_pandas()
    others = df.index[(df.object_category != 3) & (df.track_id != "AV")][:5]
    df.loc[others[:3], "position_x"] = np.nan
    df.loc[others[3:], "velocity_y"] = np.inf
    df.to_parquet(pqf)
    return {(df.track_id[i], int(df.timestep[i])) for i in others}


def _cul_de_sac(m):
    lane = next(iter(m["lane_segments"].values()))
    lane["left_lane_boundary"] = lane["left_lane_boundary"][:1]


def _truncate(d):
    pqf = _files(d)[0]
    data = pqf.read_bytes()
    pqf.write_bytes(data[: len(data) // 2])


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("raw")
    dirs = write_synthetic(root, 8, seed=21)
    bad = {}
    _no_focal(dirs[0]); bad[dirs[0].name] = "focal"
    _truncate(dirs[1]); bad[dirs[1].name] = "cannot read parquet"
    _files(dirs[2])[1].unlink(); bad[dirs[2].name] = "does not exist"
    mp = _files(dirs[3])[1]
    mp.write_text(mp.read_text()[:500]); bad[dirs[3].name] = "cannot read map"
    handled = {"nan": dirs[4].name, "culdesac": dirs[5].name, "empty": dirs[6].name}
    nan_cells = _nan_rows(dirs[4])
    _edit_map(dirs[5], _cul_de_sac)
    _edit_map(dirs[6], lambda m: m.update(lane_segments={}))
    return root, dirs, bad, handled, nan_cells


def test_run_finishes_and_reports_each_problem(raw, tmp_path):
    root, dirs, bad, handled, nan_cells = raw
    out = tmp_path / "out"
    s = preprocess(root, out, workers=2, progress=False)
    good = sorted(d.name for d in dirs if d.name not in bad)
    assert s.done == good and not s.skipped
    failures = json.loads((out / "failures.json").read_text())
    assert {f["id"] for f in failures} == set(bad)
    for f in failures:
        assert bad[f["id"]] in f["reason"], f
        assert Path(f["path"]).name == f"scenario_{f['id']}.parquet"

    # Handled cases: written, with what was repaired.
    nan = load_npz(out / "train" / f"{handled['nan']}.npz")
    assert s.repairs[handled["nan"]] == {"dropped_observations": 5}
    ids = list(nan["agent_ids"])
    for track, t in nan_cells:
        assert not nan["x_valid"][ids.index(track), t]
    for k in ("x_positions", "x_velocity", "x_angles"):
        assert np.isfinite(nan[k]).all()
    cds = load_npz(out / "train" / f"{handled['culdesac']}.npz")
    assert s.repairs[handled["culdesac"]] == {"resampled_lanes": 1}
    assert cds["lane_positions"].shape[1:] == (20, 2) and np.isfinite(cds["lane_positions"]).all()
    empty = load_npz(out / "train" / f"{handled['empty']}.npz")
    assert empty["lane_positions"].shape == (0, 20, 2) and empty["lane_attr"].shape == (0, 3)

    # Index: one entry per written scenario, matching the files.
    index = read_index(out)
    assert index["lane_points"] == 20 and index["total_steps"] == 110
    entries = {e["id"]: e for e in index["scenarios"]}
    assert sorted(entries) == good
    for sid, e in entries.items():
        d = load_npz(out / e["path"])
        ref = load_scenario(root / "train" / sid)
        assert e["split"] == "train" and e["path"] == f"train/{sid}.npz"
        assert e["num_actors"] == len(ref["agent_ids"]) == len(d["agent_ids"])
        assert e["num_lanes"] == len(ref["lane_attr"])
        for k, v in ref.items():
            np.testing.assert_array_equal(d[k], v, err_msg=k)

    # Re-run: finished scenarios are skipped, failures retried and reported again.
    s2 = preprocess(root, out, workers=1, progress=False)
    assert s2.done == [] and sorted(s2.skipped) == good
    assert {f["id"] for f in s2.failed} == set(bad)
    assert read_index(out)["scenarios"] == index["scenarios"]
    assert not list(out.rglob("*.tmp"))


def test_split_argument_and_rerun_after_a_fix(raw, tmp_path):
    import shutil

    from pmcore.config import DataConfig

    root, dirs, _, _, _ = raw
    flat = tmp_path / "flat" / dirs[7].name  # no <split>/ level: the split argument decides
    shutil.copytree(dirs[7], flat)
    map_file = _files(flat)[1]
    saved = map_file.read_bytes()
    map_file.unlink()
    out = tmp_path / "out"
    s = preprocess(tmp_path / "flat", out, progress=False, split="val")
    assert [f["id"] for f in s.failed] == [flat.name] and not s.done
    map_file.write_bytes(saved)
    s = preprocess(tmp_path / "flat", out, progress=False, split="val")
    assert s.done == [flat.name] and not s.failed
    assert str(load_npz(out / "val" / f"{flat.name}.npz")["split"]) == "val"
    assert json.loads((out / "failures.json").read_text()) == []
    with pytest.raises(ValueError, match="lane_points"):
        preprocess(tmp_path / "flat", out, cfg=DataConfig(lane_points=10), progress=False)


def test_load_npz_refuses_bad_files(tmp_path):
    p = tmp_path / "x.npz"
    p.write_bytes(b"not a zip")
    with pytest.raises(ContractError, match="x.npz"):
        load_npz(p)
    np.savez(tmp_path / "obj.npz", x_positions=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ContractError, match="obj.npz"):
        load_npz(tmp_path / "obj.npz")
    np.savez(tmp_path / "part.npz", x_positions=np.zeros((1, 110, 2), np.float32))
    with pytest.raises(ContractError, match="missing fields"):
        load_npz(tmp_path / "part.npz")


def test_cli_synth_preprocess_bench(tmp_path, capsys):
    from pmcore.cli import main

    raw, out = tmp_path / "raw", tmp_path / "out"
    assert main(["synth", "--out", str(raw), "--scenes", "3", "--seed", "4"]) == 0
    (raw / "train" / "broken").mkdir()
    (raw / "train" / "broken" / "scenario_broken.parquet").write_bytes(b"PAR1 nope")
    assert main(["preprocess", "--raw", str(raw), "--out", str(out), "--quiet",
                 "--config", "tiny"]) == 0
    text = capsys.readouterr().out
    assert "3 done, 0 skipped, 1 failed" in text and "FAILED broken: cannot read parquet" in text
    assert len(read_index(out)["scenarios"]) == 3
    only_bad = tmp_path / "bad"
    (only_bad / "x").mkdir(parents=True)
    (only_bad / "x" / "scenario_x.parquet").write_bytes(b"")
    assert main(["preprocess", "--raw", str(only_bad), "--out", str(tmp_path / "o2"),
                 "--quiet"]) == 2
    assert main(["preprocess", "--raw", str(tmp_path / "missing"), "--out", str(out)]) == 2
    js = tmp_path / "bench.json"
    assert main(["bench", "preprocess", "--raw", str(raw), "--synthetic", "2", "--repeats", "1",
                 "--json", str(js)]) == 0
    res = json.loads(js.read_text())
    assert res["real"]["scenarios"] == 3 and res["synthetic"]["scenarios"] == 2
    assert [f["id"] for f in res["real"]["failed"]] == ["broken"]
    assert res["real"]["ms_per_scenario"] > 0 and res["real"]["scenarios_per_s"] > 0
