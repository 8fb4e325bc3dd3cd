"""pmtorch.device: automatic choice, clear errors, safe import beside a broken torch_npu."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from pmtorch.device import DeviceError, distributed_backend, npu_status, select_device

ROOT = Path(__file__).resolve().parents[1]


def test_auto_picks_cpu_here_and_says_so():
    if npu_status()[0] or torch.cuda.is_available():
        pytest.skip("this machine has an accelerator")
    dev, msg = select_device("auto")
    assert dev == torch.device("cpu")
    assert "cpu" in msg and "auto" in msg and "no NPU" in msg


def test_explicit_cpu():
    assert select_device("cpu")[0].type == "cpu"


def test_npu_absent_gives_clear_error():
    if npu_status()[0]:
        pytest.skip("an NPU is present")
    with pytest.raises(DeviceError, match="torch-npu") as e:
        select_device("npu")
    assert "--device cpu" in str(e.value) and "CANN" in str(e.value)


def test_unknown_device_rejected():
    with pytest.raises(DeviceError, match="expected auto, npu, cuda or cpu"):
        select_device("tpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")
def test_bench_on_an_absent_device_is_one_line_and_exit_2(tmp_path, capsys):
    """`pmtorch bench --device cuda` without CUDA: refused before any work (no data written,
    no model built), one error line naming the flag."""
    from pmtorch.cli import main

    out = tmp_path / "bench.json"
    assert main(["bench", "--config", "tiny", "--synthetic", "2", "--quick", "--device", "cuda",
                 "--json", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--device cuda" in err[0] and "Traceback" not in err[0]
    assert not out.exists()


def test_backends():
    assert distributed_backend("cpu") == "gloo"
    assert distributed_backend(torch.device("cuda", 0)) == "nccl"
    assert distributed_backend("meta") == "gloo"


def test_import_with_broken_torch_npu(tmp_path):
    """A torch_npu that raises ImportError on import (as without CANN) must not break pmtorch."""
    pkg = tmp_path / "torch_npu"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("raise ImportError('libascendcl.so: cannot open shared object file')\n")
    code = textwrap.dedent("""
        import os, pmtorch
        assert os.environ.get("TORCH_DEVICE_BACKEND_AUTOLOAD") == "0", os.environ.get("TORCH_DEVICE_BACKEND_AUTOLOAD")
        import pmtorch.model
        from pmtorch.device import select_device, npu_status, DeviceError
        ok, why = npu_status()
        assert not ok and "libascendcl" in why, why
        dev, msg = select_device("auto")
        print(dev.type, msg)
        try:
            select_device("npu")
        except DeviceError as e:
            print("ERR", e)
    """)
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}{os.pathsep}{ROOT}")
    env.pop("TORCH_DEVICE_BACKEND_AUTOLOAD", None)
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert "ERR --device npu" in r.stdout and "libascendcl" in r.stdout


@pytest.mark.parametrize("cores,policy,want", [(2, "PASSIVE", 2), (2, "", 1), (1, "", 1),
                                               (8, "", 7), (8, "passive", 8)])
def test_cpu_threads_default(cores, policy, want, monkeypatch):
    """--threads 0: every core with passive OpenMP waits; with active waits one core fewer, and
    1 on 2 cores (the spinning team loses its regions to the loader and other processes)."""
    from pmtorch.device import cpu_threads

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_WAIT_POLICY", policy)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(cores)))
    assert cpu_threads(0)[0] == want
    assert cpu_threads(3) == (3, "--threads")
    monkeypatch.setenv("OMP_NUM_THREADS", "5")
    assert cpu_threads(0) == (torch.get_num_threads(), "OMP_NUM_THREADS")


def test_cli_sets_passive_waits_before_torch_loads():
    """pmtorch train in a fresh process sets OMP_WAIT_POLICY=PASSIVE (before torch, and with it
    OpenMP, is imported) and takes every core of the CPU set by default."""
    code = textwrap.dedent("""
        import os, sys
        from pmtorch import cli
        cli._cmd_train = lambda args, cfg: print(os.environ.get("OMP_WAIT_POLICY"),
                                                 args.threads_note) or 0
        sys.exit(cli.main(["train", "--config", "tiny", "--synthetic", "1", "--out", "x"]))
    """)
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    cores = len(os.sched_getaffinity(0))
    assert r.stdout.split()[0] == "PASSIVE"
    assert r.stdout.split(None, 1)[1].startswith(f"{cores} CPU thread"), r.stdout
