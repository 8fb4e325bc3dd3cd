"""Multi-process data parallelism that really runs: two pmjax processes (jax.distributed, local
coordinator, one CPU device each) and two pmtorch processes (torchrun, gloo) give the train
step of one process on the whole batch: the losses of two steps, the first step's gradients and
the BatchNorm statistics after it (the lane BatchNorm rows of the global batch: the processes'
own lane maxima differ; tests/dist_runner.py). Heavy: three processes compile the tiny model
at once, minutes on 2 shared cores (PM_FULL=1 runs them)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
RUNNER = str(ROOT / "tests" / "dist_runner.py")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("JAX_COORDINATOR", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID",
                                "RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_"))}
    env.update(JAX_PLATFORMS="cpu", OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT), **extra)
    return env


def _wait(procs, timeout=600):
    outs = []
    for p in procs:
        try:
            o, _ = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        outs.append(o)
    for p, o in zip(procs, outs):
        assert p.returncode == 0, o[-4000:]


def _compare(single: Path, multi: Path, tol: float) -> None:
    with np.load(single) as a, np.load(multi) as b:
        assert int(a["world"]) == 1 and int(b["world"]) == 2
        assert sorted(a.files) == sorted(b.files)
        assert np.allclose(a["losses"], b["losses"], rtol=tol, atol=tol), \
            (a["losses"], b["losses"])
        names = [k for k in a.files if k.startswith(("grad", "bn"))]
        assert any(k.startswith("bn") for k in names) and any(k.startswith("grad") for k in names)
        for k in names:
            scale = max(float(np.abs(a[k]).max()), 1.0)
            err = float(np.abs(a[k] - b[k]).max()) / scale
            assert err <= tol, (k, err)


def _single(kind: str, out: Path) -> None:
    _wait([subprocess.Popen([sys.executable, RUNNER, kind, str(out)], cwd=ROOT, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)])


@pytest.mark.heavy
def test_two_jax_processes_equal_one(tmp_path):
    """jax.distributed with a local coordinator: process i holds rows [2i, 2i + 2) of the batch,
    pmjax.train.shard_batch assembles the global array (make_array_from_process_local_data),
    and the step is the single process's on all 4 rows."""
    port = _port()
    procs = [subprocess.Popen([sys.executable, RUNNER, "jax", str(tmp_path / "multi.npz")],
                              cwd=ROOT, env=_env(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                                                 JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i)),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    _single("jax", tmp_path / "single.npz")
    _wait(procs)
    _compare(tmp_path / "single.npz", tmp_path / "multi.npz", 1e-5)


@pytest.mark.heavy
def test_torchrun_two_processes_equal_one(tmp_path):
    """torchrun --nnodes 1 --nproc-per-node 2 (gloo): DDP gradients, synchronised BatchNorm
    (lane rows from the all-reduced lane maximum) and the all-reduced loss equal one process's
    on the whole batch."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc-per-node",
           "2", "--master-port", str(_port()), RUNNER, "torch", str(tmp_path / "multi.npz")]
    procs = [subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)]
    _single("torch", tmp_path / "single.npz")
    _wait(procs)
    _compare(tmp_path / "single.npz", tmp_path / "multi.npz", 1e-5)


@pytest.mark.heavy
def test_pmjax_train_command_on_two_processes(tmp_path):
    """The multi-host command of docs/SCALE.md on one machine: two `pmjax train` processes of
    batch 2 (JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID, one shared --out)
    log the losses and validation metrics of one process of batch 4 on the same scenes."""
    import json

    from pmcore.config import load_config
    from pmcore.preprocess import preprocess
    from pmcore.synthetic import write_synthetic

    sets = ["data.split_points=[50]", "data.history_steps=30", "model.dropout=0",
            "model.attn_dropout=0", "model.drop_path=0", "model.agent_drop_path=0",
            "train.epochs=1", "train.log_every=1", "eval.plot_scenes=1"]
    cfg = load_config("tiny", sets)
    write_synthetic(tmp_path / "raw", 8, seed=0)
    write_synthetic(tmp_path / "raw", 4, seed=1, split="val")
    preprocess(tmp_path / "raw", tmp_path / "data", cfg=cfg.data, progress=False)

    def cmd(out, batch):
        args = ["train", "--config", "tiny", "--data", str(tmp_path / "data"), "--out",
                str(out), "--quiet", *sum([["--set", s] for s in sets], []),
                "--set", f"data.batch_size={batch}"]
        return [sys.executable, "-c", "import sys; from pmjax.cli import main; "
                "sys.exit(main(sys.argv[1:]))", *args]

    port = _port()
    procs = [subprocess.Popen(cmd(tmp_path / "multi", 2), cwd=ROOT,
                              env=_env(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                                       JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i)),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    procs.append(subprocess.Popen(cmd(tmp_path / "single", 4), cwd=ROOT, env=_env(),
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    _wait(procs, timeout=1200)

    def rows(run):
        return [json.loads(x) for x in (tmp_path / run / "log.jsonl").read_text().splitlines()]

    multi, single = rows("multi"), rows("single")
    assert [(r["split"], r["step"]) for r in multi] == [(r["split"], r["step"]) for r in single]
    assert [r["step"] for r in single if r["split"] == "train"] == [1, 2]
    for a, b in zip(single, multi):
        # step 1 at 1e-5; after it 1e-3: the processes' rows reach the global batch in another
        # order than the single process's (0 2 1 3), and AdamW maps the float-order
        # differences of near-zero gradients to lr-sized updates (test_jax_sharded)
        tol = 1e-5 if a["step"] == 1 and a["split"] == "train" else 1e-3
        for k in ("loss", "grad_norm", "minADE6", "minFDE6", "val_loss"):
            if k in a:
                assert abs(a[k] - b[k]) <= tol * max(1.0, abs(a[k])), (a["step"], k, a[k], b[k])
    assert (tmp_path / "multi" / "metrics.json").is_file()
