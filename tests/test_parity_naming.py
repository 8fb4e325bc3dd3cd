"""parity.naming: the layer-type table and the strict converters in both directions.

The round trips of every preset are in test_parity_presets.py."""

import warnings

import pytest
import torch

from parity import naming, twins
from pmcore.config import load_config
from pmcore.llm_weights import random_llm_weights

pmtorch_model = pytest.importorskip("pmtorch.model", reason="pmtorch/model.py not written yet")
pmjax_model = pytest.importorskip("pmjax.model", reason="pmjax/model.py not written yet")

NARROW_LLM = ["llm.hidden_size=32", "llm.intermediate_size=48", "llm.num_heads=4",
              "llm.num_kv_heads=2", "llm.head_dim=8"]


def _build(cfg, seed):
    """(pmtorch model, abstract pmjax model of the same tree)."""
    w = random_llm_weights(cfg.llm, seed) if cfg.llm.enabled else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = pmtorch_model.build_model(cfg, llm_tensors=w, seed=seed)
        return t, twins.abstract_like(pmjax_model.build_model(cfg, llm_tensors=w, seed=seed))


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
    cfg = load_config("tiny")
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
    other = load_config("tiny", ["model.trajectory_stream=true"])
    _, j2 = _build(other, 1)
    with pytest.raises(naming.NamingError, match="traj_embed"):
        naming.torch_to_jax(t, j2)
    with pytest.raises(naming.NamingError, match="traj_embed"):
        naming.jax_to_torch(j2, t)



def test_jax_to_torch_refusals_name_the_leaf():
    """A pmjax state with a missing, extra, misshapen, mistyped or wrong-kind leaf is refused
    on the way to torch, naming the leaf (and nothing is loaded into the torch model)."""
    import jax.numpy as jnp
    from flax import nnx

    cfg = load_config("tiny")
    t, _ = _build(cfg, 1)
    before = {k: v.clone() for k, v in t.state_dict().items()}

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        j0 = pmjax_model.build_model(cfg, llm_tensors=random_llm_weights(cfg.llm, 2), seed=2)

    def fresh():
        return nnx.clone(j0)

    j = fresh()
    naming.jax_to_torch(j, t, load=False)  # the unmodified tree converts
    j.pos_embed.fc2.bias = None                                         # missing leaf
    with pytest.raises(naming.NamingError, match=r"missing \[\('pos_embed', 'fc2', 'bias'\)\]"):
        naming.jax_to_torch(j, t)
    j = fresh()
    j.decoder.extra = nnx.Param(jnp.zeros(3))                           # extra leaf
    with pytest.raises(naming.NamingError, match=r"unexpected \[\('decoder', 'extra'\)\]"):
        naming.jax_to_torch(j, t)
    j = fresh()
    j.pos_embed.fc1.kernel.set_value(jnp.zeros((4, 5)))                 # misshapen: (4, D) wanted
    with pytest.raises(naming.NamingError, match=r"\('pos_embed', 'fc1', 'kernel'\) -> pos_embed\.fc1\.weight"):
        naming.jax_to_torch(j, t)
    j = fresh()
    j.norm.scale.set_value(j.norm.scale.get_value().astype(jnp.bfloat16))  # wrong dtype
    with pytest.raises(naming.NamingError, match=r"\('norm', 'scale'\).*bfloat16"):
        naming.jax_to_torch(j, t)
    j = fresh()
    j.norm.bias = nnx.BatchStat(j.norm.bias.get_value())                # wrong variable kind
    with pytest.raises(naming.NamingError, match=r"\('norm', 'bias'\) is a buffer but norm\.bias"):
        naming.jax_to_torch(j, t)
    j = fresh()
    q = j.llm.layers[0].self_attn.q_proj
    q.kernel = nnx.Param(q.kernel.get_value())                          # a frozen leaf made trainable
    with pytest.raises(naming.NamingError, match=r"q_proj', 'kernel'\) is a param but .*q_proj\.weight is a torch frozen"):
        naming.jax_to_torch(j, t)
    after = t.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
