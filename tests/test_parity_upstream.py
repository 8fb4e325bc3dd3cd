"""parity.upstream: upstream Lightning checkpoints built from the recorded key lists import
into both twins; extra or missing keys are refused by name."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from parity import naming, twins, upstream
from pmcore.config import load_config

UP = Path(__file__).resolve().parents[2] / "shared" / "data" / "upstream"
pmtorch_model = pytest.importorskip("pmtorch.model", reason="pmtorch/model.py not written yet")


def _keys(name):
    p = UP / f"{name}_state_dict.json"
    if not p.is_file():
        pytest.skip(f"{p} absent (the upstream key lists live in ../shared/data/upstream)")
    return json.loads(p.read_text())["state_dict"]


def _random_sd(keys, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, (shape, dtype) in keys.items():
        if dtype == "int64":
            out[k] = torch.tensor(5, dtype=torch.int64)
        elif k.endswith("norm.weight") and k.startswith(("pangu.norm", "llama.norm")):
            out[k] = torch.ones(shape)
        else:
            out[k] = torch.randn(shape, generator=g)
    return out


def _lightning_file(tmp_path, sd):
    path = tmp_path / "epoch=0-step=1.ckpt"
    torch.save({"state_dict": {f"model.{k}": v for k, v in sd.items()}, "epoch": 0,
                "global_step": 1, "pytorch-lightning_version": "2.4.0"}, path)
    return path


@pytest.mark.parametrize("name,preset", [("RealMotion", "realmotion"),
                                         ("RealMotion_pangu", "pangumotion")])
def test_full_size_import_into_both_twins(tmp_path, name, preset):
    sd = _random_sd(_keys(name))
    cfg = load_config(preset)
    model = pmtorch_model.PanguMotion(cfg)
    upstream.load_into_torch(model, upstream.read_upstream(_lightning_file(tmp_path, sd)))
    ours = model.state_dict()
    # hand-checked entries of the mapping
    if name == "RealMotion":
        w = sd["blocks.1.attn.in_proj_weight"]                                # (3D, D)
        assert torch.equal(ours["blocks.1.attn.q_proj.weight"], w[:128])
        assert torch.equal(ours["blocks.1.attn.v_proj.weight"], w[256:])
        assert torch.equal(ours["scene_interact.inter_blocks.1.attn.k_proj.bias"],
                           sd["scene_interact.inter_blocks.1.attn.in_proj_bias"][128:256])
        assert torch.equal(ours["stream_loc.fc3.weight"], sd["stream_loc.4.weight"])
        assert torch.equal(ours["hist_embed.levels.2.blocks.1.attn.out_proj.weight"],
                           sd["hist_embed.levels.2.blocks.1.attn.proj.weight"])
    else:
        assert torch.equal(ours["llm.layers.0.self_attn.out_proj.bias"],
                           sd["pangu.layers.0.self_attn.o_proj.bias"])
        assert torch.equal(ours["llm_in.weight"], sd["pangu_dim_mapper1.weight"])
        assert torch.equal(ours["llm_out.weight"], sd["pangu_dim_mapper2.weight"])
    nat = sd["hist_embed.levels.0.blocks.0.attn.qkv.weight"]                  # (3*32, 32)
    assert torch.equal(ours["hist_embed.levels.0.blocks.0.attn.k_proj.weight"], nat[32:64])
    assert torch.equal(ours["lane_embed.first_conv.fc1.weight"], sd["lane_embed.first_conv.0.weight"][..., 0])
    assert torch.equal(ours["lane_embed.second_conv.norm.running_var"], sd["lane_embed.second_conv.1.running_var"])
    assert torch.equal(ours["hist_embed.norms.2.bias"], sd["hist_embed.norm2.bias"])
    assert torch.equal(ours["decoder.pi.fc2.weight"], sd["decoder.pi.2.weight"])
    assert torch.equal(ours["hist_embed.embed.weight"], sd["hist_embed.embed.proj.weight"])
    # every upstream value lands somewhere: totals agree
    assert sum(v.numel() for v in ours.values()) == sum(v.numel() for v in sd.values())
    # and into the jax twin through the naming table
    pytest.importorskip("pmjax.model", reason="pmjax/model.py not written yet")
    j, only = twins.torch_to_jax_model(model)
    from flax import nnx

    flat = {tuple(p): v for p, v in nnx.to_flat_state(nnx.state(j))}
    np.testing.assert_array_equal(np.asarray(flat[("blocks", 0, "attn", "q_proj", "kernel")][...]),
                                  ours["blocks.0.attn.q_proj.weight"].numpy().T)


def test_llama_key_list_maps_on_meta_tensors():
    """The 202M-parameter LLaMA variant, shapes only: every key maps, shapes equal."""
    keys = _keys("RealMotion_llama")
    cfg = load_config("llamamotion")
    with torch.device("meta"):
        model = pmtorch_model.PanguMotion(cfg)
    target = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    sd = {k: torch.empty(s, dtype=getattr(torch, d), device="meta") for k, (s, d) in keys.items()}
    mapped = upstream.map_state_dict(sd, target)
    assert set(mapped) == set(target)
    assert upstream.map_key("llama.layers.0.feed_forward.w3.weight")[0] == "llm.layers.0.mlp.up_proj.weight"
    assert upstream.map_key("llama.layers.0.ffn_norm.weight")[0] == \
        "llm.layers.0.post_attention_layernorm.weight"


def test_realmotion_i_key_list_maps():
    keys = _keys("RealMotion_I")
    with torch.device("meta"):
        model = pmtorch_model.PanguMotion(load_config("realmotion_i"))
    target = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    sd = {k: torch.empty(s, dtype=getattr(torch, d), device="meta") for k, (s, d) in keys.items()}
    assert set(upstream.map_state_dict(sd, target)) == set(target)


def test_refuses_extra_missing_and_wrong_shape(tmp_path):
    keys = _keys("RealMotion_I")
    with torch.device("meta"):
        model = pmtorch_model.PanguMotion(load_config("realmotion_i"))
    target = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    sd = {k: torch.empty(s, dtype=getattr(torch, d), device="meta") for k, (s, d) in keys.items()}
    extra = dict(sd, **{"decoder.loc.6.weight": torch.empty(3, 3, device="meta")})
    with pytest.raises(upstream.UpstreamError, match=r"unexpected upstream keys \['decoder\.loc\.6\.weight'\]"):
        upstream.map_state_dict(extra, target)
    missing = {k: v for k, v in sd.items() if k != "hist_embed.norm1.weight"}
    with pytest.raises(upstream.UpstreamError, match=r"missing \['hist_embed\.norms\.1\.weight'\]"):
        upstream.map_state_dict(missing, target)
    wrong = dict(sd, **{"pos_embed.2.bias": torch.empty(64, device="meta")})
    with pytest.raises(upstream.UpstreamError, match=r"pos_embed\.2\.bias -> pos_embed\.fc2\.bias"):
        upstream.map_state_dict(wrong, target)
    bad = tmp_path / "bad.ckpt"
    torch.save({"state_dict": {"model.a": torch.zeros(1), "b": torch.zeros(1)}}, bad)
    with pytest.raises(upstream.UpstreamError, match="without the Lightning prefix"):
        upstream.read_upstream(bad)


def test_cli_convert_upstream_to_pmtorch_checkpoint(tmp_path):
    from parity.cli import main
    from pmtorch.checkpoint import restore_checkpoint

    sd = _random_sd(_keys("RealMotion_I"), seed=3)
    src = _lightning_file(tmp_path, sd)
    assert main(["convert", "upstream", str(src), str(tmp_path / "ours"),
                 "--config", "realmotion_i"]) == 0
    model = pmtorch_model.PanguMotion(load_config("realmotion_i"))
    side = restore_checkpoint(tmp_path / "ours", model, restore_rng=False)
    assert side["source"] == f"upstream:{src.name}"
    assert torch.equal(model.state_dict()["decoder.loc.fc1.bias"], sd["decoder.loc.0.bias"])
    bad = _lightning_file(tmp_path, {**sd, "extra_head.weight": torch.zeros(2)})
    assert main(["convert", "upstream", str(bad), str(tmp_path / "x"), "--config",
                 "realmotion_i"]) == 2
