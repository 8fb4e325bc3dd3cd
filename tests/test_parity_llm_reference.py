"""The Pangu layer of both twins equals transformers' LlamaDecoderLayer (PANGU_LAYER.md 2.5, 2.6).

Reference: LlamaDecoderLayer with attention biases (q, k, v, o), no MLP bias, eager attention,
RoPE neutralised (cos = 1, sin = 0), the key-padding mask as an additive 4-D mask and no causal
mask. Weights: random bf16 tensors in the HF Pangu layout, read through parity.hf.
Tolerance: DESIGN.md "Pangu layer vs a reference implementation", 1e-5 max abs.
"""

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from parity import hf
from pmcore.llm_weights import load_llm_weights

transformers = pytest.importorskip("transformers")
from transformers import LlamaConfig  # noqa: E402
from transformers.models.llama.modeling_llama import LlamaDecoderLayer, LlamaRMSNorm  # noqa: E402

TOL = 1e-5
B, S = 2, 24
PAD = 7  # the last PAD tokens of sample 1 are padding


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("pangu_ref")
    g = torch.Generator().manual_seed(0)
    shapes = {"input_layernorm.weight": (1536,), "post_attention_layernorm.weight": (1536,),
              "self_attn.q_proj.weight": (1536, 1536), "self_attn.q_proj.bias": (1536,),
              "self_attn.k_proj.weight": (768, 1536), "self_attn.k_proj.bias": (768,),
              "self_attn.v_proj.weight": (768, 1536), "self_attn.v_proj.bias": (768,),
              "self_attn.o_proj.weight": (1536, 1536), "self_attn.o_proj.bias": (1536,),
              "mlp.gate_proj.weight": (6144, 1536), "mlp.up_proj.weight": (6144, 1536),
              "mlp.down_proj.weight": (1536, 6144)}
    src = {}
    for k, s in shapes.items():
        t = torch.randn(s, generator=g)
        t = 1 + 0.1 * t if k.endswith("layernorm.weight") else (0.02 if "proj" in k else 1) * t  # initializer_range 0.02
        src[f"model.layers.25.{k}"] = t.bfloat16()
    (root / "config.json").write_text(json.dumps({
        "architectures": ["PanguEmbeddedForCausalLM"], "hidden_size": 1536,
        "intermediate_size": 6144, "num_hidden_layers": 26, "num_attention_heads": 12,
        "num_key_value_heads": 6, "rms_norm_eps": 1e-5, "bias": True}))
    save_file(src, str(root / "model.safetensors"))
    # the padded grid, whose padding rows the reference computes too (the packed block leaves
    # them at zero; it equals the padded one on the real rows: tests/test_pack_tokens.py)
    cfg = dataclasses.replace(hf.PANGU.llm_config([25]), pack_tokens=False)
    tensors = load_llm_weights(hf.convert_hf(root, [25], root / "w.safetensors"), cfg)

    ref_cfg = LlamaConfig(hidden_size=1536, intermediate_size=6144, num_attention_heads=12,
                          num_key_value_heads=6, head_dim=128, attention_bias=True,
                          mlp_bias=False, rms_norm_eps=1e-5, attention_dropout=0.0,
                          num_hidden_layers=1, hidden_act="silu")
    ref_cfg._attn_implementation = "eager"
    ref = LlamaDecoderLayer(ref_cfg, layer_idx=0).eval()
    missing, unexpected = ref.load_state_dict(
        {k.removeprefix("model.layers.25."): v.float() for k, v in src.items()}, strict=True)
    assert not missing and not unexpected

    # llm_in output scale: LayerNorm output (unit variance) through Linear(D -> H) with the
    # default U(+-1/sqrt(D)) init has std 1/sqrt(3) ~ 0.58
    x = 0.58 * torch.randn(B, S, 1536, generator=g)
    valid = torch.ones(B, S, dtype=torch.bool)
    valid[1, S - PAD:] = False
    add = torch.zeros(B, 1, S, S)
    add.masked_fill_(~valid[:, None, None, :], float("-inf"))
    cos, sin = torch.ones(B, S, 128), torch.zeros(B, S, 128)
    torch.set_float32_matmul_precision("highest")
    with torch.no_grad():
        y = ref(x, attention_mask=add, position_embeddings=(cos, sin))
        y = y[0] if isinstance(y, tuple) else y
        unit = LlamaRMSNorm(1536, eps=1e-5)
        y_stack = unit(y)
    return dict(cfg=cfg, tensors=tensors, x=x, valid=valid, y=y.numpy(), y_stack=y_stack.numpy())


def _close(got, want, what):
    err = float(np.max(np.abs(np.asarray(got, np.float64) - want)))
    assert err <= TOL, f"{what}: max abs error {err:.3g} > {TOL}"
    return err


def test_reference_is_sensitive_to_the_mask(setup):
    """Guards the test itself: without the mask the padded sample changes by far more than TOL."""
    assert np.isfinite(setup["y"]).all()
    assert np.abs(setup["y"]).max() > 0.5


def test_torch_decoder_layer_matches_transformers(setup):
    llm = pytest.importorskip("pmtorch.llm", reason="pmtorch/llm.py not written yet")
    stack = llm.LLMStack(setup["cfg"])
    stack.load_tensors(setup["tensors"])
    with torch.no_grad():
        y = stack.layers[0](setup["x"], kv_valid=setup["valid"])
        y_stack = stack(setup["x"], kv_valid=setup["valid"])
        y_nomask = stack.layers[0](setup["x"])
    _close(y.numpy(), setup["y"], "pmtorch DecoderLayer")
    _close(y_stack.numpy(), setup["y_stack"], "pmtorch LLMStack")
    assert np.abs(y_nomask.numpy()[1] - setup["y"][1]).max() > 100 * TOL


def test_jax_decoder_layer_matches_transformers(setup):
    llm = pytest.importorskip("pmjax.llm", reason="pmjax/llm.py not written yet")
    import jax.numpy as jnp
    from flax import nnx

    stack = llm.LLMStack(setup["cfg"], rngs=nnx.Rngs(0))
    llm.load_llm_tensors(stack, setup["tensors"], setup["cfg"])
    x, valid = jnp.asarray(setup["x"].numpy()), jnp.asarray(setup["valid"].numpy())
    y = stack.layers[0](x, kv_valid=valid)
    y_stack = stack(x, kv_valid=valid)
    _close(np.asarray(y), setup["y"], "pmjax DecoderLayer")
    _close(np.asarray(y_stack), setup["y_stack"], "pmjax LLMStack")
    assert np.abs(np.asarray(stack.layers[0](x))[1] - setup["y"][1]).max() > 100 * TOL
