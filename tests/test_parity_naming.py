"""parity.naming: the layer-type table, strict converters, torch -> jax -> torch bit-exact."""

import dataclasses
import warnings

import numpy as np
import pytest
import torch

from parity import naming, twins
from pmcore.config import config_to_dict, list_presets, load_config
from pmcore.llm_weights import random_llm_weights

pmtorch_model = pytest.importorskip("pmtorch.model", reason="pmtorch/model.py not written yet")
pmjax_model = pytest.importorskip("pmjax.model", reason="pmjax/model.py not written yet")

NARROW_LLM = ["llm.hidden_size=32", "llm.intermediate_size=48", "llm.num_heads=4",
              "llm.num_kv_heads=2", "llm.head_dim=8"]


def _cfg(preset, narrow=True):
    cfg = load_config(preset)
    if narrow and cfg.llm.enabled:
        cfg = load_config(preset, NARROW_LLM)
    return cfg


def _tree_signature(cfg):
    """Presets that differ only in data/train settings or LLM source layers share a tree."""
    d = config_to_dict(cfg)
    return repr((d["model"], cfg.llm.kind != "none", min(len(cfg.llm.layers), 2), cfg.llm.bias))


def _unique_presets():
    seen, out = {}, []
    for p in list_presets():
        sig = _tree_signature(_cfg(p))
        if sig not in seen:
            seen[sig] = p
            out.append(p)
    return out


def _build(cfg, seed):
    w = random_llm_weights(cfg.llm, seed) if cfg.llm.enabled else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # the jax side is an abstract skeleton: every leaf is assigned by the converter (an
        # unassigned one would stay a ShapeDtypeStruct and fail the comparison below)
        return pmtorch_model.build_model(cfg, llm_tensors=w, seed=seed), twins.jax_skeleton(cfg)


def _round_trip(cfg):
    t1, j = _build(cfg, 1)
    with torch.no_grad():  # non-trivial BatchNorm statistics and counters
        for m in t1.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.normal_()
                m.running_var.uniform_(0.5, 2)
                m.num_batches_tracked.fill_(7)
    only = naming.torch_to_jax(t1, j)
    t2 = twins.torch_skeleton(cfg)
    naming.jax_to_torch(j, t2, only)
    a, b = t1.state_dict(), t2.state_dict()
    assert set(a) == set(b)
    bad = [k for k in a if a[k].dtype != b[k].dtype or not torch.equal(a[k], b[k])]
    assert not bad, f"not bit-exact after torch -> jax -> torch: {bad[:5]}"
    return t1, j


def test_every_preset_has_a_tested_tree():
    assert set(_unique_presets()) <= set(list_presets())
    assert {"tiny", "realmotion", "realmotion_i", "llamamotion"} & set(_unique_presets())


@pytest.mark.parametrize("preset", _unique_presets())
def test_round_trip_bit_exact(preset):
    t, j = _round_trip(_cfg(preset))
    # hand-checked entries of the table, on real values
    from flax import nnx

    flat = {tuple(p): v for p, v in nnx.to_flat_state(nnx.state(j))}
    w = t.hist_embed.embed.weight.detach().numpy()                         # (O, I, K)
    np.testing.assert_array_equal(np.asarray(flat[("hist_embed", "embed", "kernel")][...]),
                                  w.transpose(2, 1, 0))                      # (K, I, O)
    w = t.pos_embed.fc1.weight.detach().numpy()                            # (O, I)
    np.testing.assert_array_equal(np.asarray(flat[("pos_embed", "fc1", "kernel")][...]), w.T)
    rm = t.lane_embed.first_conv.norm.running_var.numpy()
    np.testing.assert_array_equal(np.asarray(flat[("lane_embed", "first_conv", "norm", "var")][...]), rm)
    np.testing.assert_array_equal(np.asarray(flat[("actor_type_embed",)][...]),
                                  t.actor_type_embed.detach().numpy())
    if t.cfg.llm.enabled:
        assert type(flat[("llm", "layers", 0, "input_layernorm", "scale")]).__name__ == "Frozen"


def test_full_size_pangumotion_round_trip():
    _round_trip(_cfg("pangumotion", narrow=False))


def test_key_path_rules():
    assert naming.torch_key_to_jax_path("blocks.2.attn.q_proj.weight", "Linear") == (
        ("blocks", 2, "attn", "q_proj", "kernel"), "transpose")
    assert naming.torch_key_to_jax_path("hist_embed.lateral_convs.1.weight", "Conv1d") == (
        ("hist_embed", "lateral_convs", 1, "kernel"), "conv")
    assert naming.torch_key_to_jax_path("norm.weight", "LayerNorm")[0] == ("norm", "scale")
    assert naming.torch_key_to_jax_path("x.norm.running_mean", "BatchNorm")[0] == ("x", "norm", "mean")
    assert naming.torch_key_to_jax_path("x.norm.num_batches_tracked", "BatchNorm") == (
        None, naming.TORCH_ONLY)
    assert naming.torch_key_to_jax_path("llm.norm.weight", "RMSNorm")[0] == ("llm", "norm", "scale")
    assert naming.torch_key_to_jax_path("lane_type_embed", None)[0] == ("lane_type_embed",)
    for key, lt in [("blocks.2.attn.q_proj.weight", "Linear"), ("a.0.weight", "Conv1d"),
                    ("n.bias", "LayerNorm"), ("b.running_var", "BatchNorm"),
                    ("llm.layers.0.post_attention_layernorm.weight", "RMSNorm"), ("p", None)]:
        assert naming.jax_path_to_torch_key(naming.torch_key_to_jax_path(key, lt)[0], lt) == key
    with pytest.raises(naming.NamingError, match="running_mean"):
        naming.torch_key_to_jax_path("fc.running_mean", "Linear")


def test_strict_refusals_name_the_key():
    cfg = _cfg("tiny")
    t, j = _build(cfg, 1)
    sd = t.state_dict()
    extra = dict(sd, **{"decoder.extra.weight": torch.zeros(1)})
    with pytest.raises(naming.NamingError, match=r"decoder\.extra\.weight"):
        naming.torch_to_jax(t, j, extra)
    missing = {k: v for k, v in sd.items() if k != "norm.bias"}
    with pytest.raises(naming.NamingError, match=r"norm\.bias"):
        naming.torch_to_jax(t, j, missing)
    wrong = dict(sd, **{"pos_embed.fc2.bias": torch.zeros(3)})
    with pytest.raises(naming.NamingError, match=r"pos_embed\.fc2\.bias"):
        naming.torch_to_jax(t, j, wrong)
    half = dict(sd, **{"pos_embed.fc2.bias": sd["pos_embed.fc2.bias"].double()})
    with pytest.raises(naming.NamingError, match="float64"):
        naming.torch_to_jax(t, j, half)
    # a jax tree with a leaf the torch tree lacks
    other = load_config("tiny", ["model.trajectory_stream=true"] + NARROW_LLM)
    _, j2 = _build(other, 1)
    with pytest.raises(naming.NamingError, match="traj_embed"):
        naming.torch_to_jax(t, j2)
    with pytest.raises(naming.NamingError, match="traj_embed"):
        naming.jax_to_torch(j2, t)

