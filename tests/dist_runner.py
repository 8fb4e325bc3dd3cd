"""One process of tests/test_distributed.py: a tiny model's train steps on its share of a fixed
global batch, data-parallel over processes (pmjax: jax.distributed on CPU devices; pmtorch:
torchrun + gloo), or on the whole batch in one process. Writes the loss of each step, the
gradients of the first step and the BatchNorm statistics after it to an .npz (process 0).

    python tests/dist_runner.py jax OUT.npz            (JAX_COORDINATOR_ADDRESS etc. set, or one
                                                        process)
    torchrun --nproc-per-node 2 tests/dist_runner.py torch OUT.npz
"""

from __future__ import annotations

import os
import sys

import numpy as np

OVERRIDES = ["data.split_points=[50]", "data.history_steps=30", "model.dropout=0",
             "model.attn_dropout=0", "model.drop_path=0", "model.agent_drop_path=0"]
B, N, M, STEPS = 4, 8, 16, 2


def global_batch(cfg) -> dict:
    """The fixed global batch. Rows 0-1 have 6 lanes and rows 2-3 all 16, so that under data
    parallelism over 2 processes each process's own lane maximum (6 on process 0) differs from
    the batch's (16): the lane BatchNorm rows must follow the global batch (pmcore.masks)."""
    from pmjax.testing import random_batch

    b = random_batch(cfg, B=B, N=N, M=M, seed=1)
    b["lane_key_valid"][:, :2, 6:] = False
    b["lane_valid"][:, :2, 6:] = False
    b["lane_positions"][:, :2, 6:] = 0
    b["lane_key_valid"][:, 2:, :] = True
    return b


def rows(batch: dict, rank: int, world: int) -> dict:
    """This process's rows of axis 1 (B): consecutive blocks, as the global array is assembled."""
    k = B // world
    return {n: v[:, rank * k:(rank + 1) * k] for n, v in batch.items()}


def run_jax(out: str) -> None:
    import jax
    from flax import nnx

    from pmcore.config import load_config
    from pmcore.llm_weights import random_llm_weights
    from pmjax.loss import clip_loss
    from pmjax.model import build_model
    from pmjax.train import Trainer, init_distributed, make_mesh, shard_batch

    init_distributed()
    rank, world = jax.process_index(), jax.process_count()
    cfg = load_config("tiny", OVERRIDES)
    local = rows(global_batch(cfg), rank, world)
    mesh = make_mesh() if world > 1 else None
    t = Trainer(build_model(cfg, llm_tensors=random_llm_weights(cfg.llm, 0)), cfg, 1, mesh=mesh)

    def grads(state, graphdef, b):
        model = nnx.merge(graphdef, state)[0]
        return nnx.grad(lambda m: clip_loss(m, b, cfg, train=True)[0],
                        argnums=nnx.DiffState(0, nnx.Param))(model)

    rep = {"out_shardings": jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())} \
        if mesh is not None else {}
    g = jax.jit(grads, static_argnums=1, **rep)(t.state, t.graphdef, shard_batch(local, mesh))
    def flat(tree):
        return {jax.tree_util.keystr(p): np.asarray(jax.device_get(v))
                for p, v in jax.tree_util.tree_leaves_with_path(tree)}

    g = flat(g)
    rng = jax.random.key(0)
    losses = [float(t.step(local, rng)["loss"])]
    stats = flat(nnx.state(nnx.merge(t.graphdef, t.state)[0], nnx.BatchStat))  # before donation
    for _ in range(STEPS - 1):
        losses.append(float(t.step(local, rng)["loss"]))
    if rank == 0:
        np.savez(out, losses=np.array(losses), world=world,
                 **{"grad" + k: v for k, v in g.items()},
                 **{"bn" + k: v for k, v in stats.items()})


def run_torch(out: str) -> None:
    import torch

    from pmcore.config import load_config
    from pmtorch.model import build_model
    from pmtorch.optim import make_optimizer
    from pmtorch.train import init_distributed, train_step, wrap_model

    info = init_distributed("cpu")
    torch.manual_seed(0)
    cfg = load_config("tiny", OVERRIDES)
    local = rows(global_batch(cfg), info.rank, info.world)
    model = build_model(cfg)
    runner = wrap_model(model, info)
    opt = make_optimizer(model, cfg.train)
    losses, grads, stats = [], {}, {}
    for step in range(STEPS):
        losses.append(train_step(runner, opt, local, cfg, info)["loss"])
        if step == 0:
            grads = {n: p.grad.detach().numpy().copy() for n, p in model.named_parameters()
                     if p.grad is not None}
            stats = {n: b.detach().numpy().copy() for n, b in model.named_buffers()
                     if "running" in n}
    if info.rank == 0:
        np.savez(out, losses=np.array(losses), world=info.world,
                 **{"grad" + k: v for k, v in grads.items()},
                 **{"bn" + k: v for k, v in stats.items()})


if __name__ == "__main__":
    {"jax": run_jax, "torch": run_torch}[sys.argv[1]](sys.argv[2])
    sys.stdout.flush()
    os._exit(0)  # no distributed teardown races at exit
