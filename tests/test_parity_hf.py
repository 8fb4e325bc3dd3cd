"""parity.hf: HF / Meta checkpoints in their exact layout -> the LLM weights file."""

import json

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from parity import hf
from parity.cli import main
from pmcore.llm_weights import expected_llm_shapes, file_sha256, load_llm_weights, read_llm_metadata

PANGU_CONFIG = {  # PANGU_LAYER.md 1a
    "architectures": ["PanguEmbeddedForCausalLM"], "model_type": "PanguEmbedded",
    "hidden_size": 1536, "intermediate_size": 6144, "num_hidden_layers": 26,
    "num_attention_heads": 12, "num_key_value_heads": 6, "hidden_act": "silu",
    "rms_norm_eps": 1e-05, "rope_theta": 4000000.0, "bias": True, "tie_word_embeddings": True,
    "torch_dtype": "bfloat16", "vocab_size": 153376,
}
HF_SHAPES = {  # PANGU_LAYER.md 3.1, the HF names
    "input_layernorm.weight": (1536,), "self_attn.q_proj.weight": (1536, 1536),
    "self_attn.q_proj.bias": (1536,), "self_attn.k_proj.weight": (768, 1536),
    "self_attn.k_proj.bias": (768,), "self_attn.v_proj.weight": (768, 1536),
    "self_attn.v_proj.bias": (768,), "self_attn.o_proj.weight": (1536, 1536),
    "self_attn.o_proj.bias": (1536,), "post_attention_layernorm.weight": (1536,),
    "mlp.gate_proj.weight": (6144, 1536), "mlp.up_proj.weight": (6144, 1536),
    "mlp.down_proj.weight": (1536, 6144),
}


def hf_layer(i: int, seed: int, shapes=HF_SHAPES, dtype=torch.bfloat16) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = {f"model.layers.{i}.{k}": torch.randn(s, generator=g).to(dtype) for k, s in shapes.items()}
    out[f"model.layers.{i}.self_attn.rotary_emb.inv_freq"] = torch.rand(64, generator=g)  # float32
    return out


@pytest.fixture(scope="module")
def pangu_dirs(tmp_path_factory):
    """One full-size bf16 layer 25 (plus layer 24's attention), written once: a single-file
    checkpoint and a two-shard one with layer 25 split across the shards."""
    root = tmp_path_factory.mktemp("pangu")
    t = hf_layer(25, 0)
    t["model.norm.weight"] = torch.ones(1536, dtype=torch.bfloat16)
    single = root / "single"
    single.mkdir()
    (single / "config.json").write_text(json.dumps(PANGU_CONFIG))
    save_file(t, str(single / "model.safetensors"))
    sharded = root / "sharded"
    sharded.mkdir()
    (sharded / "config.json").write_text(json.dumps(PANGU_CONFIG))
    a = {k: v for k, v in t.items() if "self_attn" in k or "input_layernorm" in k}
    b = {k: v for k, v in t.items() if k not in a}
    save_file(a, str(sharded / "model-00001-of-00002.safetensors"))
    save_file(b, str(sharded / "model-00002-of-00002.safetensors"))
    wm = {k: "model-00001-of-00002.safetensors" for k in a}
    wm.update({k: "model-00002-of-00002.safetensors" for k in b})
    (sharded / "model.safetensors.index.json").write_text(
        json.dumps({"metadata": {"total_size": 0}, "weight_map": wm}))
    return {"single": single, "sharded": sharded, "tensors": t}


def _assert_exact(out_path, tensors, layers=(25,)):
    got = load_llm_weights(out_path, hf.PANGU.llm_config(layers))
    assert set(got) == set(expected_llm_shapes(hf.PANGU.llm_config(layers)))
    for j, i in enumerate(layers):
        for ours, src in hf.HF_NAMES.items():
            ref = tensors[f"model.layers.{i}.{src}"].float().numpy()  # bf16 -> fp32 exact
            np.testing.assert_array_equal(got[f"layers.{j}.{ours}"], ref)
    return got


@pytest.mark.parametrize("layout", ["single", "sharded"])
def test_pangu_converts_exactly(pangu_dirs, tmp_path, layout):
    out = hf.convert_hf(pangu_dirs[layout], [25], tmp_path / "w.safetensors")
    got = _assert_exact(out, pangu_dirs["tensors"])
    assert not any("inv_freq" in k for k in got)
    meta = read_llm_metadata(out)
    assert json.loads(meta["source_layers"]) == [25] and meta["kind"] == "pangu"
    assert json.loads(meta["source_config"]) == PANGU_CONFIG
    sha = json.loads(meta["source_sha256"])
    files = sorted(p.name for p in pangu_dirs[layout].glob("*.safetensors"))
    assert sorted(sha) == files  # the split layer is read from both shards
    assert sha[files[0]] == file_sha256(pangu_dirs[layout] / files[0])


def test_cli_convert_pangu(pangu_dirs, tmp_path, capsys):
    out = tmp_path / "cli.safetensors"
    assert main(["convert", "pangu", "--hf", str(pangu_dirs["single"]), "--layers", "25",
                 "--out", str(out)]) == 0
    _assert_exact(out, pangu_dirs["tensors"])
    assert "wrote" in capsys.readouterr().out


def test_refuses_missing_layer_tensor(pangu_dirs, tmp_path):
    with pytest.raises(hf.ConvertError, match=r"model\.layers\.24\.input_layernorm\.weight"):
        hf.convert_hf(pangu_dirs["single"], [24, 25], tmp_path / "w.safetensors")
    with pytest.raises(hf.ConvertError, match="model.layers.24"):
        hf.convert_hf(pangu_dirs["sharded"], [24], tmp_path / "w.safetensors")
    assert not (tmp_path / "w.safetensors").exists()


def test_refuses_layer_out_of_range(pangu_dirs, tmp_path, capsys):
    with pytest.raises(hf.ConvertError, match=r"\[26\] out of range 0\.\.25"):
        hf.convert_hf(pangu_dirs["single"], [26], tmp_path / "w.safetensors")
    assert main(["convert", "pangu", "--hf", str(pangu_dirs["single"]), "--layers", "-1",
                 "--out", str(tmp_path / "w.safetensors")]) == 2
    assert "out of range" in capsys.readouterr().err


@pytest.mark.parametrize("field,value", [("architectures", ["LlamaForCausalLM"]),
                                         ("hidden_size", 2048), ("num_hidden_layers", 34),
                                         ("num_key_value_heads", 8), ("intermediate_size", 12800),
                                         ("bias", False), ("rms_norm_eps", 1e-6)])
def test_refuses_wrong_config_naming_the_field(tmp_path, field, value):
    (tmp_path / "config.json").write_text(json.dumps({**PANGU_CONFIG, field: value}))
    with pytest.raises(hf.ConvertError) as e:
        hf.convert_hf(tmp_path, [25], tmp_path / "w.safetensors")
    assert f"{field} = {value!r}" in str(e.value) and "config.json" in str(e.value)


def test_refuses_wrong_shape(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps(PANGU_CONFIG))
    small = {k: (s[0] // 2,) + s[1:] for k, s in HF_SHAPES.items()}
    save_file(hf_layer(25, 1, small), str(tmp_path / "model.safetensors"))
    with pytest.raises(hf.ConvertError, match=r"model\.layers\.25\.input_layernorm\.weight has "
                                              r"shape \(768,\), expected \(1536,\)"):
        hf.convert_hf(tmp_path, [25], tmp_path / "w.safetensors")


def test_refuses_index_naming_absent_shard(pangu_dirs, tmp_path):
    d = tmp_path / "broken"
    d.mkdir()
    (d / "config.json").write_text(json.dumps(PANGU_CONFIG))
    (d / "model.safetensors.index.json").write_text(
        json.dumps({"weight_map": {"model.layers.25.input_layernorm.weight": "gone.safetensors"}}))
    with pytest.raises(hf.SourceError, match="gone.safetensors"):
        hf.convert_hf(d, [25], tmp_path / "w.safetensors")


# LLaMA: the real layer is 202M parameters, so the tables are exercised on a narrow spec.
TINY_LLAMA = hf.SourceSpec("llama", "LlamaForCausalLM", 64, 4, 4, 4, 192, False, 1e-6)
LLAMA_CONFIG = {"architectures": ["LlamaForCausalLM"], "hidden_size": 64, "num_hidden_layers": 4,
                "num_attention_heads": 4, "intermediate_size": 192, "rms_norm_eps": 1e-6}


def _llama_shapes(h=64, i=192):
    return {"input_layernorm.weight": (h,), "self_attn.q_proj.weight": (h, h),
            "self_attn.k_proj.weight": (h, h), "self_attn.v_proj.weight": (h, h),
            "self_attn.o_proj.weight": (h, h), "post_attention_layernorm.weight": (h,),
            "mlp.gate_proj.weight": (i, h), "mlp.up_proj.weight": (i, h),
            "mlp.down_proj.weight": (h, i)}


def test_llama_hf_bin_and_meta(tmp_path):
    t = hf_layer(3, 7, _llama_shapes(), dtype=torch.float16)
    hfd = tmp_path / "hf"
    hfd.mkdir()
    (hfd / "config.json").write_text(json.dumps(LLAMA_CONFIG))
    torch.save(t, hfd / "pytorch_model.bin")
    out = hf.convert_hf(hfd, [3], tmp_path / "a.safetensors", TINY_LLAMA)
    got = load_llm_weights(out, TINY_LLAMA.llm_config([3]))
    assert len(got) == 9
    np.testing.assert_array_equal(got["layers.0.self_attn.out_proj.weight"],
                                  t["model.layers.3.self_attn.o_proj.weight"].float().numpy())
    # the same layer under Meta names: w1 = gate, w3 = up, w2 = down
    meta_names = {"input_layernorm.weight": "attention_norm.weight",
                  "self_attn.q_proj.weight": "attention.wq.weight",
                  "self_attn.k_proj.weight": "attention.wk.weight",
                  "self_attn.v_proj.weight": "attention.wv.weight",
                  "self_attn.o_proj.weight": "attention.wo.weight",
                  "post_attention_layernorm.weight": "ffn_norm.weight",
                  "mlp.gate_proj.weight": "feed_forward.w1.weight",
                  "mlp.up_proj.weight": "feed_forward.w3.weight",
                  "mlp.down_proj.weight": "feed_forward.w2.weight"}
    md = tmp_path / "meta"
    md.mkdir()
    (md / "params.json").write_text(json.dumps(  # FFN 32 * ceil(170 / 32) = 192
        {"dim": 64, "multiple_of": 32, "n_heads": 4, "n_layers": 4, "norm_eps": 1e-6,
         "vocab_size": -1}))
    meta_sd = {f"layers.3.{meta_names[k]}": t[f"model.layers.3.{k}"] for k in meta_names}
    meta_sd["layers.3.attention.inner_attention.rope.freqs"] = torch.ones(8)
    torch.save(meta_sd, md / "consolidated.00.pth")
    out2 = hf.convert_meta(md, [3], tmp_path / "b.safetensors", TINY_LLAMA)
    got2 = load_llm_weights(out2, TINY_LLAMA.llm_config([3]))
    for k in got:
        np.testing.assert_array_equal(got2[k], got[k])
    assert json.loads(read_llm_metadata(out2)["source_sha256"]).keys() == {"consolidated.00.pth"}


def test_llama_config_checks():
    real = {"architectures": ["LlamaForCausalLM"], "hidden_size": 4096, "num_hidden_layers": 32,
            "num_attention_heads": 32, "num_key_value_heads": 32, "intermediate_size": 11008,
            "rms_norm_eps": 1e-6, "attention_bias": False}
    hf.check_hf_config(real, hf.LLAMA, "config.json")
    with pytest.raises(hf.ConvertError, match="attention_bias = True"):
        hf.check_hf_config({**real, "attention_bias": True}, hf.LLAMA, "config.json")
    with pytest.raises(hf.ConvertError, match="rms_norm_eps = 1e-05"):
        hf.check_hf_config({**real, "rms_norm_eps": 1e-5}, hf.LLAMA, "config.json")
    params = {"dim": 4096, "multiple_of": 256, "n_heads": 32, "n_layers": 32, "norm_eps": 1e-6,
              "vocab_size": -1}  # LM4VisualEncoding's LLaMA-7B params: FFN 11008
    hf.meta_spec_check(params, hf.LLAMA, "params.json")
    with pytest.raises(hf.ConvertError, match="n_layers = 40"):
        hf.meta_spec_check({**params, "n_layers": 40}, hf.LLAMA, "params.json")
