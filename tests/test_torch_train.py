"""pmtorch loss, optimiser groups, schedule, frozen block, DDP gradients, training progress."""

import json
import math
import os
import socket
import warnings

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from pmcore.config import load_config
from pmtorch.model import PanguMotion, build_model
from pmtorch.optim import make_optimizer, param_groups
from pmtorch.train import ClipRunner, DistInfo, train_step, wrap_model
from torch_fakes import fake_batch

NO_DROPOUT = ["model.dropout=0.0", "model.attn_dropout=0.0", "model.drop_path=0.0",
              "model.agent_drop_path=0.0"]


def quiet_build(cfg, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return build_model(cfg, **kw)


@pytest.mark.parametrize("preset,decay,no_decay", [("pangumotion", 2_730_368, 19_025),
                                                   ("realmotion", 2_881_920, 26_313)])
def test_weight_decay_groups_equal_anchors(preset, decay, no_decay):
    with torch.device("meta"):
        model = PanguMotion(load_config(preset))
    g = param_groups(model, 0.01)
    assert sum(p.numel() for p in g[0]["params"]) == decay
    assert sum(p.numel() for p in g[1]["params"]) == no_decay
    assert g[0]["weight_decay"] == 0.01 and g[1]["weight_decay"] == 0.0
    names = set(g[1]["names"])
    assert {"actor_type_embed", "lane_type_embed", "norm.weight"} <= names
    assert not any(n.startswith("llm.") for n in g[0]["names"] + g[1]["names"])


# the schedule and a hand-checked frame loss of both twins: test_train_spec.py


def test_frozen_block_unchanged_and_not_optimised():
    cfg = load_config("tiny")
    model = quiet_build(cfg)
    frozen = {k: v.clone() for k, v in model.llm.state_dict().items()}
    opt = make_optimizer(model, cfg.train)
    in_opt = {id(p) for g in opt.param_groups for p in g["params"]}
    assert not any(id(p) in in_opt for p in model.llm.parameters())
    runner = ClipRunner(model, cfg)
    before = model.llm_in.weight.clone()
    for s in range(3):
        train_step(runner, opt, fake_batch(cfg, seed=s), cfg)
        assert not model.llm.training
    for k, v in model.llm.state_dict().items():
        assert torch.equal(v, frozen[k]), k
        assert model.llm.get_parameter(k).grad is None
    assert not torch.equal(before, model.llm_in.weight)  # gradients pass through the block
    assert all(len(opt.state[p]) == 0 for p in model.llm.parameters())


def _grads(model):
    return {n: p.grad.detach().clone() for n, p in model.named_parameters() if p.grad is not None}


def _ddp_worker(rank, world, port, overrides, batch, out_path):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world)
    try:
        torch.set_num_threads(1)
        cfg = load_config("tiny", overrides)
        model = quiet_build(cfg).double()
        info = DistInfo(rank, world, rank, torch.device("cpu"))
        runner = wrap_model(model, info)
        opt = make_optimizer(model, cfg.train)
        B = batch["origin"].shape[1]
        lo, hi = rank * B // world, (rank + 1) * B // world
        shard = {k: v[:, lo:hi] for k, v in batch.items()}
        row = train_step(runner, opt, shard, cfg, info)
        if rank == 0:
            arrays = {"loss": np.array(row["loss"])}
            arrays.update({f"grad/{k}": v.numpy() for k, v in _grads(model).items()})
            arrays.update({f"state/{k}": v.numpy() for k, v in model.state_dict().items()})
            np.savez(out_path, **arrays)
    finally:
        torch.distributed.destroy_process_group()


@pytest.mark.parametrize("fast", [True, False])
def test_ddp_two_processes_equal_single_process(tmp_path, fast):
    """DDP (gloo, synchronised BatchNorm, global others-loss count) on two halves of a batch
    gives the single-process gradients of the whole batch, with pmtorch.fast's packed encoders
    (the synchronised statistics then carry the padded lanes' weight) and the reference tree. Float64: in
    float32 the lane encoder's BatchNorm backward amplifies summation-order rounding to ~1e-3
    relative (the float64 run agrees to 1e-15), which would hide logic errors behind noise."""
    overrides = NO_DROPOUT + ["model.trajectory_stream=true",
                              f"model.fast={str(fast).lower()}"]
    cfg = load_config("tiny", overrides)
    batch = fake_batch(cfg, B=4, N=5, M=7, n_valid=[5, 2, 4, 3], m_valid=[7, 3, 5, 6], seed=5)
    model = quiet_build(cfg).double()
    opt = make_optimizer(model, cfg.train)
    row = train_step(ClipRunner(model, cfg), opt, batch, cfg)
    ref_grads, ref_state = _grads(model), model.state_dict()

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "rank0.npz"
    mp.start_processes(_ddp_worker, args=(2, port, overrides, batch, str(out)), nprocs=2,
                       join=True, start_method="spawn")
    with np.load(out, allow_pickle=False) as z:
        loss = float(z["loss"])
        grads = {k[5:]: z[k] for k in z.files if k.startswith("grad/")}
        state = {k[6:]: z[k] for k in z.files if k.startswith("state/")}
    assert math.isclose(loss, row["loss"], rel_tol=1e-12)
    assert set(grads) == set(ref_grads)
    err = {k: float(np.abs(grads[k] - ref_grads[k].numpy()).max()) for k in grads}
    worst = max(err.values())
    assert worst < 1e-6, sorted(err.items(), key=lambda kv: -kv[1])[:8]
    for k in ("lane_embed.first_conv.norm.running_mean", "lane_embed.second_conv.norm.running_var"):
        np.testing.assert_allclose(state[k], ref_state[k].numpy(), atol=1e-6, rtol=1e-6)
    worst_p = max(float(np.abs(state[k] - ref_state[k].numpy()).max()) for k in state)
    assert worst_p < 1e-6, worst_p


def test_tiny_learns_eight_synthetic_scenes(tmp_path):
    """tiny preset, 8 synthetic AV2 scenes through ingest/preprocess/dataset: minADE6 on the
    same scenes falls by at least half in 24 steps."""
    from pmcore.batching import BatchLoader
    from pmcore.dataset import SceneDataset
    from pmcore.preprocess import preprocess
    from pmcore.synthetic import write_synthetic
    from pmtorch.train import evaluate, fit

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # 2 threads on 2 shared cores oversubscribe badly
    try:
        cfg = load_config("tiny", NO_DROPOUT + ["train.epochs=12", "train.lr=1e-2",
                                                "train.min_lr=1e-3", "train.eval_every_epochs=0"])
        write_synthetic(tmp_path / "raw", 8, seed=0)
        preprocess(tmp_path / "raw", tmp_path / "pre", cfg=cfg.data, progress=False)
        ds = SceneDataset(tmp_path / "pre", cfg.data)
        assert len(ds) == 8
        model = quiet_build(cfg)
        val = BatchLoader(ds, cfg, batch_size=8)
        before = evaluate(model, val.epoch(0), cfg)["minADE6"]
        res = fit(model, cfg, BatchLoader(ds, cfg, shuffle=True, seed=0), val, tmp_path / "run",
                  progress=False, echo=lambda *a: None)
        after = res["history"][-1]["minADE6"]
        assert res["step"] == 24
        assert after < 0.5 * before, (before, after)
        assert (tmp_path / "run" / "learning_curve.png").stat().st_size > 1000
        rows = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
        assert rows[0]["step"] == 1 and "loss" in rows[0] and "minADE6" in rows[-1]
    finally:
        torch.set_num_threads(threads)
