"""parity convert torch2jax / jax2torch: trained checkpoints, torch -> jax -> torch bit-exact."""

import json

import pytest
import torch
from safetensors.torch import load_file

from parity.cli import main
from pmcore.config import load_config
from pmcore.llm_weights import random_llm_weights

pmtorch_model = pytest.importorskip("pmtorch.model", reason="pmtorch/model.py not written yet")
pytest.importorskip("pmjax.checkpoint", reason="pmjax/checkpoint.py not written yet")


def _trained_checkpoint(path):
    """A tiny pmtorch checkpoint after two AdamW steps (non-zero moments, BN counters 2)."""
    from pmjax.testing import random_batch
    from pmtorch.checkpoint import save_checkpoint
    from pmtorch.loss import clip_loss
    from pmtorch.optim import make_optimizer

    cfg = load_config("tiny")
    model = pmtorch_model.build_model(cfg, llm_tensors=random_llm_weights(cfg.llm), seed=3)
    model.llm_sha256 = "random:0"
    opt = make_optimizer(model, cfg.train)
    batch = {k: torch.from_numpy(v) for k, v in random_batch(cfg, seed=1).items()
             if v.dtype.kind not in "US"}
    model.train()
    for _ in range(2):
        opt.zero_grad()
        clip_loss(model, batch, cfg)[0].backward()
        opt.step()
    return save_checkpoint(path, model, opt, meta={"step": 2, "epoch": 1, "batch_in_epoch": 1})


def test_torch_jax_torch_bit_exact(tmp_path):
    src = _trained_checkpoint(tmp_path / "t" / "ck")
    assert main(["convert", "torch2jax", str(src), str(tmp_path / "jax")]) == 0
    from pmjax.checkpoint import Checkpointer

    meta = Checkpointer(tmp_path / "jax").read_meta()
    assert meta["step"] == 2 and meta["epoch"] == 1 and meta["llm_identity"] == "random:0"
    assert meta["config"]["name"] == "tiny"
    assert main(["convert", "jax2torch", str(tmp_path / "jax"), str(tmp_path / "back" / "ck")]) == 0
    a = load_file(str(src.with_suffix(".safetensors")))
    b = load_file(str(tmp_path / "back" / "ck.safetensors"))
    assert set(a) == set(b) and any(k.startswith("optim/") for k in a)
    bad = [k for k in a if a[k].dtype != b[k].dtype or not torch.equal(a[k], b[k])]
    assert not bad, bad[:5]
    sa, sb = json.loads(src.read_text()), json.loads((tmp_path / "back" / "ck.json").read_text())
    assert sa == sb
