"""parity.upstream: upstream Lightning checkpoints built from the recorded key lists import
into both twins; extra or missing keys are refused by name."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from parity import twins, upstream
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


NARROW_LLM = ["llm.hidden_size=32", "llm.intermediate_size=48", "llm.num_heads=4",
              "llm.num_kv_heads=2", "llm.head_dim=8"]


def _narrow_pangu_sd(seed):
    """An upstream RealMotion_pangu state dict: the recorded key names and shapes, except the
    LLM-width tensors (pangu.*, pangu_dim_mapper*) narrowed to pangumotion + NARROW_LLM."""
    with torch.device("meta"):
        model = pmtorch_model.PanguMotion(load_config("pangumotion", NARROW_LLM))
    target = {k: list(v.shape) for k, v in model.state_dict().items()}
    keys = {k: ((target[upstream.map_key(k)[0]] if k.startswith("pangu") else shape), dtype)
            for k, (shape, dtype) in _keys("RealMotion_pangu").items()}
    return _random_sd(keys, seed)


def test_cli_convert_upstream_to_pmjax_checkpoint(tmp_path, capsys):
    """`parity convert upstream --framework jax`: the orbax checkpoint restores into pmjax with
    the upstream values (q/k/v split, Conv1d squeezed, transposed), the frozen block through the
    written weights file, whose sha256 is the checkpoint's LLM identity."""
    pytest.importorskip("pmjax.checkpoint", reason="pmjax/checkpoint.py not written yet")
    from flax import nnx

    from parity.cli import main
    from pmcore.config import config_from_dict
    from pmcore.llm_weights import file_sha256
    from pmjax.checkpoint import Checkpointer
    from pmjax.model import build_model
    from pmjax.train import Trainer

    sd = _narrow_pangu_sd(seed=4)
    src = _lightning_file(tmp_path, sd)
    sets = [a for o in NARROW_LLM for a in ("--set", o)]
    dst = tmp_path / "jax"
    assert main(["convert", "upstream", str(src), str(dst), "--config", "pangumotion",
                 "--framework", "jax", *sets]) == 0
    ck = Checkpointer(dst)
    meta = ck.read_meta()
    cfg = config_from_dict(meta["config"], where=str(dst))
    wfile = tmp_path / "jax.llm.safetensors"
    assert cfg.llm.weights == str(wfile) and cfg.llm.hidden_size == 32
    assert meta["llm_identity"] == file_sha256(wfile) and meta["step"] == 0
    assert meta["pmtorch"]["torch_only"] == {
        "lane_embed.first_conv.norm.num_batches_tracked": 5,
        "lane_embed.second_conv.norm.num_batches_tracked": 5}
    trainer = Trainer(build_model(cfg, seed=9), cfg, steps_per_epoch=1)  # block from wfile
    ck.restore(trainer)
    ck.close()
    from pmjax.layers import FrozenCopy   # the packed block's derived (out, in) kernel copies

    got = {tuple(p): np.asarray(v.get_value()) for p, v in nnx.to_flat_state(nnx.state(trainer.model))
           if not isinstance(v, (nnx.RngState, FrozenCopy))}

    def up(key):
        return sd[key].numpy()

    want = {  # jax path: upstream tensor, by hand: Linear (O, I) -> (I, O), Conv1d (O, I, K) -> (K, I, O)
        ("blocks", 1, "attn", "q_proj", "kernel"): up("blocks.1.attn.q_proj.weight").T,
        ("hist_embed", "levels", 0, "blocks", 0, "attn", "k_proj", "kernel"):
            up("hist_embed.levels.0.blocks.0.attn.qkv.weight")[32:64].T,
        ("hist_embed", "levels", 1, "blocks", 0, "attn", "v_proj", "bias"):
            up("hist_embed.levels.1.blocks.0.attn.qkv.bias")[128:],
        ("hist_embed", "embed", "kernel"): up("hist_embed.embed.proj.weight").transpose(2, 1, 0),
        ("hist_embed", "norms", 2, "scale"): up("hist_embed.norm2.weight"),
        ("lane_embed", "first_conv", "fc1", "kernel"): up("lane_embed.first_conv.0.weight")[..., 0].T,
        ("lane_embed", "second_conv", "norm", "var"): up("lane_embed.second_conv.1.running_var"),
        ("decoder", "pi", "fc2", "kernel"): up("decoder.pi.2.weight").T,
        ("scene_interact", "mln", "reduce", "bias"): up("scene_interact.mln.reduce.0.bias"),
        ("llm_in", "kernel"): up("pangu_dim_mapper1.weight").T,
        ("llm_out", "kernel"): up("pangu_dim_mapper2.weight").T,
        ("llm", "layers", 0, "self_attn", "out_proj", "kernel"): up("pangu.layers.0.self_attn.o_proj.weight").T,
        ("llm", "layers", 0, "mlp", "up_proj", "kernel"): up("pangu.layers.0.mlp.up_proj.weight").T,
        ("llm", "layers", 0, "post_attention_layernorm", "scale"):
            up("pangu.layers.0.post_attention_layernorm.weight"),
        ("actor_type_embed",): up("actor_type_embed"),
    }
    for path, w in want.items():
        np.testing.assert_array_equal(got[path], w, err_msg=str(path))
    # every upstream value lands in the pmjax model (BatchNorm counters stay torch-only)
    n_up = sum(v.numel() for k, v in sd.items() if not k.endswith("num_batches_tracked"))
    assert sum(a.size for a in got.values()) == n_up
    # an extra or a missing upstream key is refused by name on the jax path too, before writing
    for bad_sd, name in (({**sd, "decoder.pi.6.weight": torch.zeros(2)}, r"decoder\.pi\.6\.weight"),
                         ({k: v for k, v in sd.items() if k != "pangu.layers.0.mlp.gate_proj.weight"},
                          r"llm\.layers\.0\.mlp\.gate_proj\.weight")):
        bad_dir = tmp_path / "bad"
        bad_dir.mkdir(exist_ok=True)
        capsys.readouterr()
        assert main(["convert", "upstream", str(_lightning_file(bad_dir, bad_sd)), str(bad_dir / "jax"),
                     "--config", "pangumotion", "--framework", "jax", *sets]) == 2
        assert re.search(name, capsys.readouterr().err)
        assert not (bad_dir / "jax").exists() and not (bad_dir / "jax.llm.safetensors").exists()
