"""`parity bench`: both twins' benches as child processes, merged side by side.

The end-to-end test runs `parity bench` once on a narrow tiny model in quick mode and checks
the merged report: every pmbench.report.BENCH_KEYS key present and positive for both twins, and
every ratio recomputed by hand from the two child reports (no timing assertions)."""

from __future__ import annotations

import json
import math

import pytest

from parity import bench as parb
from parity.cli import main
from pmbench import report as rp
from pmcore.config import load_config

# One sub-scene, one agent level, one block per stage: the jax child's XLA compiles stay short.
from small_trees import ONE_FRAME as SMALL  # noqa: E402
# compile-time XLA flags and rbg dropout keys (about 3x faster train-step compile), as the
# pmjax tests use; the children inherit the environment.
from conftest import TEST_XLA_FLAGS as XLA_FAST  # noqa: E402  (the suite-wide fast-compile flags)


@pytest.fixture(scope="module")
def merged(tmp_path_factory):
    out = tmp_path_factory.mktemp("pbench") / "bench.json"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("XLA_FLAGS", XLA_FAST)
        mp.setenv("JAX_DEFAULT_PRNG_IMPL", "rbg")
        argv = ["bench", "--config", "tiny", "--batch", "2", "--steps", "1", "--synthetic", "2",
                "--quick", "--json", str(out)]
        for s in SMALL:
            argv += ["--set", s]
        rc = main(argv)
    m = json.loads(out.read_text())
    assert rc == 0, m["errors"]
    return m


@pytest.mark.heavy  # two child processes, the jax one compiles a train step; each twin's
# bench keys are checked in test_bench.py, the ratios by hand below
def test_parity_bench_both_twins(merged):
    assert list(merged["twins"]) == ["jax", "torch"] and merged["errors"] == {}
    for twin, r in merged["twins"].items():
        for k in rp.BENCH_KEYS:
            assert k in r, (twin, k)
            if k == "compile_s" and twin == "torch":
                assert r[k] == 0.0            # eager: nothing compiled
            else:
                assert r[k] is not None and r[k] > 0, (twin, k, r[k])
        # both children timed the same scenes, prepared once by the parent (--data)
        assert r["source"].startswith("data:") and r["config"] == "tiny" and r["batch"] == 2
    j, t = merged["twins"]["jax"], merged["twins"]["torch"]
    assert j["shape_GBNM"] == t["shape_GBNM"]
    assert j["tokens_padded_fraction"] == t["tokens_padded_fraction"]
    for k in rp.BENCH_KEYS:
        want = None if k == "compile_s" else j[k] / t[k]   # torch compile_s is 0
        assert merged["ratios"][k] == want, k
    # each twin's train ratio divides by the mean of the torch matmul probes around its run
    probes, by = merged["torch_matmul_probes"], merged["torch_matmul_by_twin"]
    assert merged["torch_matmul_source"] == parb.PROBE_SOURCE
    U = 2.29 / 201                                          # ANCHORS.md
    for twin, r in merged["twins"].items():
        g = merged["goals"][twin]
        assert len(probes[twin]) == 2 and all(v > 0 for v in probes[twin])
        mm = sum(probes[twin]) / 2
        assert math.isclose(by[twin], mm)
        assert math.isclose(g["train_over_upstream"], r["train_samples_per_s"] / mm / U)
        assert math.isclose(g["llm_over_matmul"], r["llm_gflops_per_s"] / r["matmul_gflops_per_s"])
        assert math.isclose(g["loader_over_train"],
                            r["loader_samples_per_s"] / r["train_samples_per_s"])
        assert "latency_ratio" not in g                     # no --llm both
    assert merged["goals"]["jax"]["train_goal"] == 1.3
    assert merged["goals"]["torch"]["train_goal"] == 1.2
    for k in ("loadavg_1m_start", "loadavg_1m_end"):
        assert merged[k] >= 0


# ------------------------------------------------------------------ no child processes
def test_matmul_denominators_mean_of_probes_else_fallback():
    reports = {"jax": {}, "torch": {}}
    d = parb.matmul_denominators(reports, {"jax": [200.0, 300.0], "torch": [250.0, None]},
                                 lambda: (222.0, "torch child (same run)"))
    assert d == {"jax": (250.0, parb.PROBE_SOURCE), "torch": (250.0, parb.PROBE_SOURCE)}
    # failed probes (None) or none run: the fallback reading
    calls = []
    d = parb.matmul_denominators(reports, {"jax": [None, None]},
                                 lambda: calls.append(1) or (222.0, "torch child (same run)"))
    assert d == {"jax": (222.0, "torch child (same run)"), "torch": (222.0, "torch child (same run)")}
    assert calls == [1]                       # the fallback is measured once, only when needed


def test_torch_matmul_probe_reads_a_rate():
    v = parb.torch_matmul_probe(256)
    assert v is not None and v > 0.1          # GFLOP/s of a 256^3 fp32 matmul, any machine


def _report(**kw):
    r = {k: 1.0 for k in rp.BENCH_KEYS}
    r.update(compute_dtype="float32", matmul_bf16_gflops_per_s=400.0, **kw)
    return r


def test_twin_ratios_by_hand():
    r = _report(train_samples_per_s=3.0, llm_gflops_per_s=180.0, matmul_gflops_per_s=240.0,
                loader_samples_per_s=60.0, infer_ms_p50=150.0, stream_step_ms_p50=50.0)
    base = _report(infer_ms_p50=100.0, stream_step_ms_p50=40.0)
    g = parb.twin_ratios("torch", r, 200.0, base)
    assert math.isclose(g["train_per_torch_matmul"], 3.0 / 200.0)
    assert math.isclose(g["train_over_upstream"], 3.0 / 200.0 / (2.29 / 201))
    assert math.isclose(g["llm_over_matmul"], 0.75) and math.isclose(g["llm_over_matmul_dtype"], 0.75)
    assert math.isclose(g["loader_over_train"], 20.0)
    assert math.isclose(g["latency_ratio"], 1.5) and math.isclose(g["stream_latency_ratio"], 1.25)
    assert g["train_goal"] == 1.2 and g["latency_goal"] == 1.25 and g["llm_goal"] == 0.7
    # bfloat16: the LLM block against the bf16 matmul; torch's train goal is 3x upstream
    g16 = parb.twin_ratios("torch", dict(r, compute_dtype="bfloat16"), 200.0)
    assert math.isclose(g16["llm_over_matmul_dtype"], 180.0 / 400.0)
    assert g16["train_goal"] == 3.0 and "latency_ratio" not in g16
    assert parb.twin_ratios("jax", dict(r, compute_dtype="bfloat16"), 200.0)["train_goal"] is None
    # missing figures (no LLM block, no torch run) give None, never a division error
    none = parb.twin_ratios("jax", _report(llm_gflops_per_s=None), None)
    assert none["llm_over_matmul"] is None and none["train_over_upstream"] is None


def test_counterpart_and_flags():
    assert parb.counterpart(load_config("pangumotion")) == ("realmotion", [])
    assert parb.counterpart(load_config("pangumotion_i")) == ("realmotion_i", [])
    assert parb.counterpart(load_config("tiny")) == (None, ["llm.kind=none"])
    assert parb.counterpart(load_config("tiny"), "realmotion") == ("realmotion", [])
    argv = parb.child_argv("jax", "tiny", ["a.b=1"], 2, 3, "/d", True, "/o.json")
    assert argv[1:4] == ["-m", "pmjax.cli", "bench"] and argv[-1] == "--quick"
    assert argv[argv.index("--set") + 1] == "a.b=1" and argv[argv.index("--data") + 1] == "/d"
    with pytest.raises(ValueError, match="--twins"):
        parb._twins("jax,tf")
    with pytest.raises(ValueError, match="no LLM block"):
        parb.run_parity_bench("realmotion", llm="both", twins=[])


def test_format_report_lists_every_key():
    m = {"config": "tiny", "batch": 2, "steps": 1, "source": "anchor", "loadavg_1m_start": 1.0,
         "loadavg_1m_end": 2.0, "wall_s": 3.0, "errors": {}, "torch_matmul_gflops_per_s": 200.0,
         "torch_matmul_source": "torch child (same run)",
         "twins": {"jax": _report(), "torch": _report(compile_s=0.0)}}
    m["goals"] = {t: parb.twin_ratios(t, r, 200.0) for t, r in m["twins"].items()}
    text = parb.format_report(m)
    for k in rp.BENCH_KEYS + ("train_over_upstream", "llm_over_matmul_dtype", "jax/torch"):
        assert k in text, k


def test_twin_ratios_prefer_the_paired_latency():
    """A report with paired_latency (both clips timed alternately in the model's process): its
    median per-pair ratio is the goal's latency_ratio; the separate runs' ratio is kept."""
    r = _report(infer_ms_p50=150.0, stream_step_ms_p50=50.0,
                paired_latency={"config": "realmotion", "latency_ratio_p50": 1.1,
                                "stream_latency_ratio_p50": 1.05, "pairs": 10})
    base = _report(infer_ms_p50=100.0, stream_step_ms_p50=40.0)
    g = parb.twin_ratios("torch", r, 200.0, base)
    assert g["latency_ratio"] == 1.1 and g["stream_latency_ratio"] == 1.05
    assert math.isclose(g["latency_ratio_separate"], 1.5)
    assert math.isclose(g["stream_latency_ratio_separate"], 1.25)
    assert "10 per-pair" in g["latency_source"]
    assert parb.twin_ratios("torch", _report(infer_ms_p50=150.0), 200.0, base)[
        "latency_source"] == parb.LATENCY_SEPARATE
    argv = parb.child_argv("torch", "pangumotion", [], 8, 8, None, False, "/o.json",
                           ("realmotion", ["data.radius=100"]))
    assert argv[argv.index("--latency-baseline") + 1] == "realmotion"
    assert argv[argv.index("--latency-baseline-set") + 1] == "data.radius=100"
    assert "--latency-baseline" not in parb.child_argv("torch", "tiny", [], 2, 1, None, False, "/o")


def test_latency_runs_each_twin_with_the_counterpart_and_merges(monkeypatch):
    """parity bench --latency: one `bench --latency` child per twin, each given the model's
    counterpart as --latency-baseline; the merged table holds every runtime's p50 / p99 per
    preset, the ORT speed-up and each twin's online overhead; a failing twin is an error."""
    from parity import latency

    def rep(runtime, ms):
        def one(scale):
            return {runtime: {"p50_ms": ms * scale, "p99_ms": 2 * ms * scale},
                    "online": {"overhead_fraction": 0.01 * scale}}
        out = {"stream_latency": {"pangumotion": one(1.0), "realmotion": one(0.5)}}
        if runtime == "torch_eager":
            for r in out["stream_latency"].values():
                r["onnxruntime"] = {"p50_ms": r["torch_eager"]["p50_ms"] / 2, "p99_ms": 1.0}
                r["ort_speedup_p50"] = 2.0
        return out

    seen = []

    def fake_run(argv, path, timeout=None):
        seen.append(argv)
        twin = "jax" if "pmjax.cli" in argv else "torch"
        if twin == "jax" and fake_run.fail:
            raise parb.BenchError("boom")
        return rep("jax_jit" if twin == "jax" else "torch_eager", 100.0)

    fake_run.fail = False
    monkeypatch.setattr(latency, "run_twin", fake_run)
    m = latency.run_latency("pangumotion", steps=7)
    assert [a[2] for a in seen] == ["pmjax.cli", "pmtorch.cli"]
    for a in seen:
        assert "--latency" in a and a[a.index("--latency-baseline") + 1] == "realmotion"
        assert a[a.index("--steps") + 1] == "7" and a[a.index("--batch") + 1] == "1"
    t = m["table"]
    assert set(t) == {"pangumotion", "realmotion"}
    assert t["pangumotion"]["jax_jit"] == {"p50_ms": 100.0, "p99_ms": 200.0}
    assert t["realmotion"]["onnxruntime"]["p50_ms"] == 25.0
    assert m["ort_speedup_p50"] == {"pangumotion": 2.0, "realmotion": 2.0}
    assert m["online_overhead"]["realmotion"] == {"jax": 0.005, "torch": 0.005}
    text = latency.format_latency_table(m)
    assert "onnxruntime" in text and "ORT over eager" in text and not m["errors"]
    fake_run.fail = True
    m = latency.run_latency("pangumotion", twins=("jax", "torch"))
    assert "boom" in m["errors"]["jax"] and set(m["twins"]) == {"torch"}
