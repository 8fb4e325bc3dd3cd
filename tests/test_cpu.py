"""pmbench.cpu (which CPU the figures come from, native bfloat16), the budgeted matmul size of
the benches, pmtorch's warning for emulated bfloat16 and parity bench's CPU notes.

The CPU descriptions are /proc/cpuinfo entries written here (flags lists shortened to what
matters), one per kind of machine this project has run on or may: the anchors' Sapphire Rapids
(AVX-512, AVX-512 BF16, AMX), an AMD EPYC Zen 3 (AVX2 only) and a
Zen 4 (AVX-512 BF16, no AMX)."""

from __future__ import annotations

import warnings

import pytest

from parity import bench as parb
from pmbench import timing as tm
from pmbench import cpu

SPR = ("processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) Processor\n"
       "flags\t\t: fpu sse2 avx avx2 fma avx512f avx512bw avx512_bf16 avx512_fp16 amx_bf16 "
       "amx_tile amx_int8\n\nprocessor\t: 1\nmodel name\t: second entry, not read\n")
ZEN3 = ("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\n"
        "flags\t\t: fpu sse2 avx avx2 fma\n")
ZEN4 = ("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9R14\n"
        "flags\t\t: avx avx2 fma avx512f avx512_bf16\n")


def _info(tmp_path, text, name="cpuinfo"):
    p = tmp_path / name
    p.write_text(text)
    return cpu.cpu_info(p)


def test_cpu_info_reads_the_first_entry(tmp_path):
    spr = _info(tmp_path, SPR, "spr")
    assert spr["model_name"] == "Intel(R) Xeon(R) Processor" and spr["vendor"] == "GenuineIntel"
    assert spr["features"] == {"avx2": True, "fma": True, "avx512f": True, "avx512_bf16": True,
                               "amx_tile": True, "amx_bf16": True}
    assert spr["native_bf16"] is True and spr["anchor_class"] is True
    zen3 = _info(tmp_path, ZEN3, "zen3")
    assert zen3["model_name"] == "AMD EPYC" and zen3["features"]["avx2"] is True
    assert not any(zen3["features"][f] for f in ("avx512f", "avx512_bf16", "amx_tile", "amx_bf16"))
    assert zen3["native_bf16"] is False and zen3["anchor_class"] is False
    zen4 = _info(tmp_path, ZEN4, "zen4")
    assert zen4["native_bf16"] is True and zen4["anchor_class"] is False   # bf16, but no AMX
    assert cpu.describe(zen4) == \
        f"AMD EPYC 9R14 ({zen4['usable_cpus']} CPUs; avx2 fma avx512f avx512_bf16)"


def test_unknown_cpu_claims_nothing(tmp_path):
    info = cpu.cpu_info(tmp_path / "absent")
    assert set(info["features"].values()) == {None}
    assert info["native_bf16"] is None and info["anchor_class"] is None
    assert cpu.bf16_note(info) is None and "instruction sets unknown" in cpu.describe(info)
    assert parb.cpu_notes(info, "bfloat16") == []


def test_bf16_note_only_without_native_bf16(tmp_path):
    note = cpu.bf16_note(_info(tmp_path, ZEN3))
    assert "AMD EPYC" in note and "AVX-512 BF16" in note and "float32" in note
    assert cpu.bf16_note(_info(tmp_path, SPR, "spr")) is None
    assert cpu.bf16_note(_info(tmp_path, ZEN4, "zen4")) is None


def test_parity_bench_cpu_notes(tmp_path):
    zen3, spr = _info(tmp_path, ZEN3), _info(tmp_path, SPR, "spr")
    notes = parb.cpu_notes(zen3, "bfloat16")
    assert len(notes) == 2 and "anchors' CPU class" in notes[0] and "bfloat16 goals" in notes[1]
    assert len(parb.cpu_notes(zen3, "float32")) == 1
    assert len(parb.cpu_notes(zen3, None)) == 1            # no LLM block: only the class note
    assert parb.cpu_notes(spr, "bfloat16") == []


def test_format_report_prints_cpu_and_notes(tmp_path):
    zen3 = _info(tmp_path, ZEN3)
    m = {"config": "x", "batch": 1, "steps": 1, "source": "anchor", "loadavg_1m_start": 0.0,
         "loadavg_1m_end": 0.0, "wall_s": 1.0, "twins": {"torch": {}}, "goals": {"torch": {}},
         "torch_matmul_gflops_per_s": 100.0, "torch_matmul_source": "probe", "errors": {},
         "cpu": zen3, "cpu_notes": parb.cpu_notes(zen3, "bfloat16")}
    text = parb.format_report(m)
    assert f"cpu: {cpu.describe(zen3)}" in text.splitlines()[1]
    assert all(n in text for n in m["cpu_notes"])


def test_fit_matmul_size_shrinks_only_slow_products():
    asked = []

    def rate(gflops):
        def seconds(m):
            asked.append(m)
            return 2.0 * m ** 3 / (gflops * 1e9)
        return seconds

    # fp32 at 100 GFLOP/s: 13 products of 2048^3 take 2.2 s, within the 20 s budget
    assert tm.fit_matmul_size(2048, rate(100.0), 13) == 2048
    assert asked == [256, 256]                     # judged on the smallest size only
    # emulated bf16 at 1 GFLOP/s: 2048 would be 223 s, 1024 28 s, 512 3.5 s
    assert tm.fit_matmul_size(2048, rate(1.0), 13) == 512
    # slower still: never below the smallest size
    assert tm.fit_matmul_size(2048, rate(0.001), 13) == 256
    assert tm.fit_matmul_size(512, rate(1.0), 13, budget_s=100.0) == 512


def test_torch_emulated_bf16_warning(tmp_path):
    import torch

    from pmtorch.device import emulated_bf16_warning

    zen3, spr = _info(tmp_path, ZEN3), _info(tmp_path, SPR, "spr")
    with pytest.warns(UserWarning, match="neither AVX-512 BF16 nor AMX"):
        assert emulated_bf16_warning("cpu", zen3) == cpu.bf16_note(zen3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")                # no warning at all
        assert emulated_bf16_warning("cpu", spr) is None
        assert emulated_bf16_warning(torch.device("cuda", 0), zen3) is None   # not a CPU


def test_jax_emulated_bf16_warning(tmp_path):
    from pmjax.host import emulated_bf16_warning

    zen3, spr = _info(tmp_path, ZEN3), _info(tmp_path, SPR, "spr")
    with pytest.warns(UserWarning, match="neither AVX-512 BF16 nor AMX"):
        assert emulated_bf16_warning("cpu", zen3) == cpu.bf16_note(zen3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert emulated_bf16_warning("cpu", spr) is None
        assert emulated_bf16_warning("tpu", zen3) is None
