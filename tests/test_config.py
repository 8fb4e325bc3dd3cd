"""pmcore.config: presets, overrides and rejection of bad keys and types."""

import dataclasses

import pytest

from pmcore.config import (ConfigError, config_from_dict, config_to_dict, list_presets,
                           load_config)

PAPER_PRESETS = {
    "realmotion_i", "realmotion", "pangumotion_i", "pangumotion", "pangumotion_sc_at",
    "llamamotion", "pangumotion_layers_23_25", "pangumotion_layers_20_25",
    "pangumotion_layer_0", "pangumotion_layer_8", "pangumotion_layer_16",
}


def test_every_paper_row_has_a_preset():
    assert PAPER_PRESETS | {"tiny", "demo"} <= set(list_presets())


@pytest.mark.parametrize("name", sorted(PAPER_PRESETS | {"tiny", "demo"}))
def test_preset_loads_and_round_trips(name):
    cfg = load_config(name)
    assert cfg.name == name
    again = config_from_dict(config_to_dict(cfg))
    assert again == cfg


def test_independent_presets_use_one_subscene_of_fifty_steps():
    for name in ("realmotion_i", "pangumotion_i"):
        cfg = load_config(name)
        assert cfg.data.split_points == (50,) and cfg.data.history_steps == 50
        assert cfg.data.num_frames == 1
        assert not cfg.model.scene_stream and not cfg.model.trajectory_stream
    for name in PAPER_PRESETS - {"realmotion_i", "pangumotion_i"}:
        cfg = load_config(name)
        assert cfg.data.split_points == (30, 40, 50) and cfg.data.history_steps == 30


def test_paper_variants_differ_where_the_paper_says():
    rm, pm, scat = (load_config(n) for n in ("realmotion", "pangumotion", "pangumotion_sc_at"))
    assert rm.llm.kind == "none" and rm.model.trajectory_stream and rm.model.attention_bias
    assert rm.model.agent_attention == "neighborhood"
    assert pm.llm.kind == "pangu" and pm.llm.layers == (25,) and not pm.model.trajectory_stream
    assert pm.model.scene_stream and not pm.model.attention_bias
    assert scat.model.trajectory_stream and scat.model.scene_stream
    assert load_config("pangumotion_layers_20_25").llm.layers == tuple(range(20, 26))
    assert load_config("pangumotion_layers_23_25").llm.layers == (23, 24, 25)
    for n in (0, 8, 16):
        assert load_config(f"pangumotion_layer_{n}").llm.layers == (n,)
    llama = load_config("llamamotion").llm
    assert (llama.kind, llama.hidden_size, llama.num_kv_heads, llama.bias, llama.rms_eps) == (
        "llama", 4096, 32, False, 1e-6)


def test_unknown_key_is_rejected_with_valid_keys_listed(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[model]\nembed_dimm = 64\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert "embed_dimm" in msg and "embed_dim" in msg and str(p) in msg


def test_unknown_section_is_rejected(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[optimizer]\nlr = 1.0\n")
    with pytest.raises(ConfigError, match="optimizer"):
        load_config(p)


@pytest.mark.parametrize("override, needle", [
    ("model.embed_dim=1.5", "int"),
    ("model.scene_stream=1", "bool"),
    ("data.split_points=30", "list"),
    ("llm.kind=gpt", "llm.kind"),
    ("llm.layers=[26]", "out of range"),
    ("data.split_points=[30, 40]", "observed_steps"),
])
def test_wrong_type_or_value_is_rejected(override, needle):
    with pytest.raises(ConfigError, match=needle):
        load_config("pangumotion", [override])


def test_overrides_apply_and_parse_toml_literals():
    cfg = load_config("pangumotion", ["train.lr=3e-4", "llm.layers=[23, 24, 25]",
                                      "llm.compute_dtype=bfloat16", "model.scene_stream=false"])
    assert cfg.train.lr == 3e-4 and cfg.llm.layers == (23, 24, 25)
    assert cfg.llm.compute_dtype == "bfloat16" and cfg.model.scene_stream is False
    with pytest.raises(ConfigError, match="valid keys"):
        load_config("pangumotion", ["train.learning_rate=1"])


def test_random_llm_weights_need_explicit_permission():
    with pytest.raises(ConfigError, match="allow_random"):
        load_config("pangumotion", ["llm.weights=random"])
    cfg = load_config("pangumotion", ["llm.weights=random", "llm.allow_random=true"])
    assert cfg.llm.weights == "random"


def test_configs_are_frozen():
    cfg = load_config("tiny")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.model.embed_dim = 3


def test_unknown_preset_lists_presets():
    with pytest.raises(ConfigError, match="pangumotion"):
        load_config("no_such_preset")
