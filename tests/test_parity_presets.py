"""Every preset in configs/ (found by glob): torch -> jax -> torch and jax -> torch -> jax are
bit-exact through parity.naming, and both twins count the same trainable and frozen parameters.

Widths: every preset keeps its own model width. The frozen LLM block carries values at full size
for `pangumotion` (one 35M-parameter Pangu layer); elsewhere a big block (hidden > 256) carries
values at a reduced LLM width (NARROW_LLM), and its full-size counts are checked on abstract
shapes (torch meta tensors, nnx.eval_shape of the LLM-sized modules) against the upstream
anchors in ../shared/data/upstream where one exists. A full LLaMA layer (202M values, ~4.6 GB and
~40 s here) does not fit this test's budget.
"""

import json
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest
import torch

from parity import naming, twins
from pmcore.config import load_config
from pmcore.llm_weights import random_llm_weights

pmtorch_model = pytest.importorskip("pmtorch.model", reason="pmtorch/model.py not written yet")
pmjax_model = pytest.importorskip("pmjax.model", reason="pmjax/model.py not written yet")
from flax import nnx  # noqa: E402

from pmjax.info import param_counts as jax_counts  # noqa: E402
from pmtorch.info import param_counts as torch_counts  # noqa: E402

PRESETS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.toml"))
UP = Path(__file__).resolve().parents[2] / "shared" / "data" / "upstream"
FULL_VALUES = {"pangumotion"}  # the frozen block with values at full size, once
NARROW_LLM = ["llm.hidden_size=32", "llm.intermediate_size=48", "llm.num_heads=4",
              "llm.num_kv_heads=2", "llm.head_dim=8"]
LLM_MODULES = ("llm_in", "llm", "llm_out")  # the modules whose shapes depend on the LLM width
ANCHORS = {"realmotion": "RealMotion", "realmotion_i": "RealMotion_I",
           "pangumotion": "RealMotion_pangu", "pangumotion_i": "RealMotion_pangu_I",
           "llamamotion": "RealMotion_llama"}


def _value_config(path):
    """(config whose values round-trip, full-size config)."""
    full = load_config(path)
    narrow = (full.llm.enabled and full.llm.hidden_size > 256 and path.stem not in FULL_VALUES)
    return (load_config(path, NARROW_LLM) if narrow else full), full


def _randomize_bn_torch(model):
    with torch.no_grad():  # non-trivial BatchNorm statistics and counters
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.normal_()
                m.running_var.uniform_(0.5, 2)
                m.num_batches_tracked.fill_(7)


def _randomize_bn_jax(model, seed):
    rng = np.random.default_rng(seed)
    for _, v in nnx.to_flat_state(nnx.state(model, nnx.BatchStat)):
        shape = v.get_value().shape
        v.set_value(jax.numpy.asarray(rng.uniform(0.5, 2, shape).astype(np.float32)))


def _jax_arrays(model) -> dict:
    """{path: (variable type name, numpy array)}; fails on an unassigned abstract leaf."""
    out = {}
    for p, v in nnx.to_flat_state(nnx.state(model)):
        if isinstance(v, nnx.RngState):
            continue
        val = v.get_value()
        assert isinstance(val, jax.Array), f"{p}: never assigned ({type(val).__name__})"
        out[tuple(p)] = (type(v).__name__, np.asarray(val))
    return out


def _assert_torch_equal(a: dict, b: dict, what: str):
    assert set(a) == set(b), f"{what}: key sets differ {sorted(set(a) ^ set(b))[:5]}"
    bad = [k for k in a if a[k].dtype != b[k].dtype or a[k].shape != b[k].shape
           or not torch.equal(a[k], b[k])]
    assert not bad, f"{what}: not bit-exact {bad[:5]}"


def _assert_counts_equal(t, j):
    tc, jc = torch_counts(t), jax_counts(j)
    assert (tc["trainable"], tc["frozen"]) == (jc["trainable"], jc["frozen"]), (tc, jc)
    assert tc["modules"] == jc["modules"]
    return tc


@pytest.fixture(scope="module", params=PRESETS, ids=[p.stem for p in PRESETS])
def preset(request):
    """(name, value config, full config, pmtorch model, concrete pmjax model), seeded."""
    path = request.param
    cfg, full = _value_config(path)
    w = random_llm_weights(cfg.llm, 11) if cfg.llm.enabled else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = pmtorch_model.build_model(cfg, llm_tensors=w, seed=1)
        _randomize_bn_torch(t)
        wj = random_llm_weights(cfg.llm, 12) if cfg.llm.enabled else None
        j = pmjax_model.build_model(cfg, llm_tensors=wj, seed=2)
        _randomize_bn_jax(j, 3)
    yield path.stem, cfg, full, t, j


def test_presets_are_discovered():
    names = {p.stem for p in PRESETS}
    assert {"tiny", "realmotion", "realmotion_i", "pangumotion", "pangumotion_i",
            "llamamotion"} <= names


def test_torch_jax_torch_bit_exact(preset):
    name, cfg, _, t1, j_init = preset
    j = twins.abstract_like(j_init)  # every leaf a ShapeDtypeStruct until the converter sets it
    only = naming.torch_to_jax(t1, j)
    arrays = _jax_arrays(j)
    assert set(only) == {k for k in t1.state_dict() if k.endswith("num_batches_tracked")}
    counts = _assert_counts_equal(t1, j)
    # the packed block's (out, in) kernel copies (FrozenCopy) are derived, not parameters
    assert counts["frozen"] == (sum(v.size for k, (kind, v) in arrays.items()
                                    if k[0] == "llm" and kind != "FrozenCopy"))
    # hand-checked entries of the table: each transform, a BatchNorm statistic, a bare parameter
    w = t1.pos_embed.fc1.weight.detach().numpy()                              # (O, I)
    np.testing.assert_array_equal(arrays[("pos_embed", "fc1", "kernel")][1], w.T)
    w = t1.hist_embed.embed.weight.detach().numpy()                           # (O, I, K)
    np.testing.assert_array_equal(arrays[("hist_embed", "embed", "kernel")][1], w.transpose(2, 1, 0))
    var = arrays[("lane_embed", "first_conv", "norm", "var")]
    assert var[0] == "BatchStat"
    np.testing.assert_array_equal(var[1], t1.lane_embed.first_conv.norm.running_var.numpy())
    np.testing.assert_array_equal(arrays[("actor_type_embed",)][1], t1.actor_type_embed.detach().numpy())
    if cfg.llm.enabled:
        q = arrays[("llm", "layers", 0, "self_attn", "q_proj", "kernel")]
        assert q[0] == "Frozen"
        np.testing.assert_array_equal(q[1], t1.llm.layers[0].self_attn.q_proj.weight.numpy().T)
        assert arrays[("llm", "layers", 0, "input_layernorm", "scale")][0] == "Frozen"
    t2 = twins.torch_skeleton(cfg)
    naming.jax_to_torch(j, t2, only)
    _assert_torch_equal(t1.state_dict(), t2.state_dict(), f"{name} torch -> jax -> torch")
    assert {n for n, p in t2.named_parameters() if not p.requires_grad} == \
        {n for n, p in t1.named_parameters() if not p.requires_grad}


def test_jax_torch_jax_bit_exact(preset):
    name, cfg, _, _, j1 = preset
    t = twins.torch_skeleton(cfg)
    naming.jax_to_torch(j1, t)
    j2 = twins.abstract_like(j1)
    naming.torch_to_jax(t, j2)
    a, b = _jax_arrays(j1), _jax_arrays(j2)
    assert set(a) == set(b)
    bad = [p for p in a if a[p][0] != b[p][0] or a[p][1].dtype != b[p][1].dtype
           or not np.array_equal(a[p][1], b[p][1])]
    assert not bad, f"{name} jax -> torch -> jax: not bit-exact {bad[:5]}"
    _assert_counts_equal(t, j1)


def test_full_size_counts(preset):
    """Both twins at the preset's full size, on abstract shapes where the values were narrow;
    equal to the upstream model's counts where one was recorded."""
    name, cfg, full, t, j = preset
    with torch.device("meta"):
        tc = torch_counts(pmtorch_model.PanguMotion(full))
    jc = jax_counts(j)
    if cfg is not full:  # swap the narrow LLM-sized modules for full-size abstract ones
        from pmjax.layers import linear
        from pmjax.llm import LLMStack

        D, H = full.model.embed_dim, full.llm.hidden_size
        big = nnx.eval_shape(lambda: nnx.Dict(
            llm_in=linear(D, H, bias=False, init="torch", rngs=nnx.Rngs(0)),
            llm=LLMStack(full.llm, rngs=nnx.Rngs(0)),
            llm_out=linear(H, D, bias=False, init="torch", rngs=nnx.Rngs(0))))
        bc = jax_counts(big)
        for m in LLM_MODULES:
            jc["modules"][m] = bc["modules"][m]
        small = jax_counts(j)["modules"]
        jc["trainable"] += bc["trainable"] - sum(small[m] for m in ("llm_in", "llm_out"))
        jc["frozen"] += bc["frozen"] - small["llm"]
    assert (tc["trainable"], tc["frozen"], tc["modules"]) == (
        jc["trainable"], jc["frozen"], jc["modules"])
    if name in ANCHORS and (UP / f"{ANCHORS[name]}_state_dict.json").is_file():
        up = json.loads((UP / f"{ANCHORS[name]}_state_dict.json").read_text())
        assert (tc["trainable"], tc["frozen"]) == (up["trainable_params"], up["frozen_params"])
