"""pmcore.llm_weights: the frozen-LLM weights file (round trip and every refusal)."""

import json

import numpy as np
import pytest
from safetensors.numpy import save_file

from pmcore.config import ConfigError, LLMConfig, load_config
from pmcore.llm_weights import (
    FORMAT, LLMWeightsError, expected_llm_shapes, file_sha256, load_llm_weights,
    random_llm_weights, read_llm_metadata, resolve_llm_weights, save_llm_weights,
)

SMALL = dict(hidden_size=16, intermediate_size=24, num_heads=4, num_kv_heads=2, head_dim=4,
             bias=True, rms_eps=1e-5, layers=(25,), num_source_layers=26)


def small_cfg(**kw) -> LLMConfig:
    return LLMConfig(**{**SMALL, **kw})


def test_expected_shapes_hand_counted():
    cfg = LLMConfig()  # the Pangu layer, PANGU_LAYER.md 3.1: 13 tensors, 35,397,120 parameters
    shapes = expected_llm_shapes(cfg)
    assert len(shapes) == 13
    assert sum(int(np.prod(s)) for s in shapes.values()) == 35_397_120
    assert shapes["layers.0.self_attn.k_proj.weight"] == (768, 1536)
    assert shapes["layers.0.mlp.down_proj.weight"] == (1536, 6144)
    llama = load_config("llamamotion").llm  # no biases: 9 tensors, 4096^2*4 + 3*4096*11008 + 2*4096
    shapes = expected_llm_shapes(llama)
    assert len(shapes) == 9
    assert sum(int(np.prod(s)) for s in shapes.values()) == 4 * 4096**2 + 3 * 4096 * 11008 + 2 * 4096


def test_round_trip_exact_with_metadata(tmp_path):
    cfg = small_cfg(layers=(23, 25))
    t = random_llm_weights(cfg, seed=3)
    assert len(t) == 26
    path = save_llm_weights(tmp_path / "w.safetensors", t, cfg, kind="pangu", source_layers=[23, 25],
                            source_config={"hidden_size": 16}, source_sha256={"a": "00"})
    back = load_llm_weights(path, cfg)
    assert set(back) == set(t)
    for k in t:
        np.testing.assert_array_equal(back[k], t[k])
    meta = read_llm_metadata(path)
    assert meta["format"] == FORMAT and meta["kind"] == "pangu"
    assert json.loads(meta["source_layers"]) == [23, 25]
    assert json.loads(meta["source_config"]) == {"hidden_size": 16}
    assert json.loads(meta["source_sha256"]) == {"a": "00"}
    assert not list(tmp_path.glob("*.partial"))


def test_random_weights_deterministic_and_distinct():
    cfg = small_cfg()
    a, b, c = random_llm_weights(cfg, 0), random_llm_weights(cfg, 0), random_llm_weights(cfg, 1)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
        assert a[k].dtype == np.float32
    w = "layers.0.self_attn.q_proj.weight"
    assert not np.array_equal(a[w], c[w])
    np.testing.assert_array_equal(a["layers.0.input_layernorm.weight"], np.ones(16, np.float32))


def _write(path, tensors, cfg, **meta_over):
    meta = {"format": FORMAT, "kind": "pangu", "source_layers": json.dumps(list(cfg.layers)),
            "source_config": "{}", "source_sha256": "{}",
            "shape": json.dumps({"hidden_size": cfg.hidden_size,
                                 "intermediate_size": cfg.intermediate_size,
                                 "num_heads": cfg.num_heads, "num_kv_heads": cfg.num_kv_heads,
                                 "head_dim": cfg.head_dim, "bias": cfg.bias,
                                 "rms_eps": cfg.rms_eps}, sort_keys=True)}
    meta.update(meta_over)
    save_file(tensors, str(path), metadata=meta)
    return path


@pytest.mark.parametrize("case", ["missing", "extra", "shape", "dtype"])
def test_refusals_on_load_name_the_key(tmp_path, case):
    cfg = small_cfg()
    t = random_llm_weights(cfg)
    key = "layers.0.self_attn.v_proj.bias"
    if case == "missing":
        del t[key]
    elif case == "extra":
        t["layers.0.self_attn.rotary_emb.inv_freq"] = np.ones(2, np.float32)
        key = "layers.0.self_attn.rotary_emb.inv_freq"
    elif case == "shape":
        t[key] = np.zeros(9, np.float32)
    else:
        t[key] = t[key].astype(np.float16)
    path = _write(tmp_path / "w.safetensors", t, cfg)
    with pytest.raises(LLMWeightsError, match=key.replace(".", r"\.")):
        load_llm_weights(path, cfg)
    # save_llm_weights checks the same before writing anything
    with pytest.raises(LLMWeightsError, match=key.replace(".", r"\.")):
        save_llm_weights(tmp_path / "v.safetensors", t, cfg, kind="pangu", source_layers=[25])
    assert not (tmp_path / "v.safetensors").exists()


def test_refuses_wrong_layer_list_and_shape_meta(tmp_path):
    cfg = small_cfg(layers=(25,))
    path = save_llm_weights(tmp_path / "w.safetensors", random_llm_weights(cfg), cfg,
                            kind="pangu", source_layers=[24])
    with pytest.raises(LLMWeightsError, match=r"\[24\].*\[25\]"):
        load_llm_weights(path, cfg)
    with pytest.raises(LLMWeightsError, match="rms_eps"):
        load_llm_weights(path, small_cfg(layers=(24,), rms_eps=1e-6))
    # two layers asked, one stored: the key set differs as well
    path2 = _write(tmp_path / "x.safetensors", random_llm_weights(cfg), cfg,
                   source_layers="[24, 25]")
    with pytest.raises(LLMWeightsError, match="layers.1."):
        load_llm_weights(path2, small_cfg(layers=(24, 25)))


def test_refuses_wrong_format_and_missing_file(tmp_path):
    cfg = small_cfg()
    with pytest.raises(LLMWeightsError, match="does not exist"):
        load_llm_weights(tmp_path / "nope.safetensors", cfg)
    path = _write(tmp_path / "w.safetensors", random_llm_weights(cfg), cfg, format="other")
    with pytest.raises(LLMWeightsError, match="other"):
        load_llm_weights(path, cfg)
    (tmp_path / "junk.safetensors").write_bytes(b"not a file")
    with pytest.raises(LLMWeightsError, match="junk"):
        load_llm_weights(tmp_path / "junk.safetensors", cfg)


def test_random_needs_allow_random_via_config():
    with pytest.raises(ConfigError, match="allow_random"):
        load_config("tiny", ["llm.allow_random=false"])
    with pytest.raises(ConfigError, match="allow_random"):
        small_cfg(weights="random")
    cfg = load_config("tiny").llm
    with pytest.warns(UserWarning, match="random"):
        t, ident = resolve_llm_weights(cfg, seed=5)
    assert ident == "random:5"
    np.testing.assert_array_equal(t["layers.0.mlp.up_proj.weight"],
                                  random_llm_weights(cfg, 5)["layers.0.mlp.up_proj.weight"])


def test_resolve_needs_a_file_and_names_the_command(tmp_path):
    with pytest.raises(LLMWeightsError, match="parity convert pangu"):
        resolve_llm_weights(small_cfg())
    assert resolve_llm_weights(LLMConfig(kind="none")) == ({}, "")
    cfg = small_cfg()
    path = save_llm_weights(tmp_path / "w.safetensors", random_llm_weights(cfg, 2), cfg,
                            kind="pangu", source_layers=[25])
    t, ident = resolve_llm_weights(small_cfg(weights=str(path)))
    assert ident == file_sha256(path) and len(ident) == 64
    assert set(t) == set(expected_llm_shapes(cfg))


def test_refuses_bf16_file_with_an_llm_error(tmp_path):
    """A raw bf16 file (e.g. an unconverted checkpoint) is refused by name, not by a numpy error."""
    import torch
    from safetensors.torch import save_file as save_torch

    cfg = small_cfg()
    t = {k: torch.from_numpy(v).bfloat16() for k, v in random_llm_weights(cfg).items()}
    path = tmp_path / "bf16.safetensors"
    meta = {"format": FORMAT, "kind": "pangu", "source_layers": "[25]", "shape": json.dumps(
        {"hidden_size": 16, "intermediate_size": 24, "num_heads": 4, "num_kv_heads": 2,
         "head_dim": 4, "bias": True, "rms_eps": 1e-5}, sort_keys=True)}
    save_torch(t, str(path), metadata=meta)
    with pytest.raises(LLMWeightsError, match="BF16"):
        load_llm_weights(path, cfg)
