"""The twins' model files mirror each other (SIGNATURES.md): the same public names, the same
parameters (names, order, defaults) of every mirrored class's constructor and forward
(`__call__` in pmjax) and of every public function, and the same return structure (the tiny
preset's modules run in both twins, outputs compared as trees of shapes).

pmjax may add only `rngs` (constructors), `key` (an RNG key) and `train` (pmtorch reads
module.training; pmtorch's `training` argument is the same switch), plus the construction-time
initialisation keywords JAX_INIT: pmjax draws each upstream initialisation when a module is
built, from the key of its place in the build order, which keeps the initial weights (and the
README main job's metrics) those of the checkpoints made so far; pmtorch re-initialises in a
post-pass (pmtorch/init.py). pmtorch may add `device`.
"""

import importlib
import inspect

import numpy as np
import pytest

from pmcore.config import load_config

FILES = ("layers", "lane_encoder", "agent_encoder", "stream", "decoder", "llm", "model")
JAX_EXTRA = {"rngs", "key", "train"}
JAX_INIT = {"init", "qkv_init", "out_init"}
TORCH_EXTRA = {"training", "device"}
# names public in one twin only, each with its reason
JAX_ONLY = {
    "layers": {"Frozen", "FrozenCopy",              # nnx variable kinds (pmtorch: requires_grad)
               "linear",                            # JAX_INIT (draws of pmjax.prng)
               "gelu", "layer_norm", "LayerNorm", "Conv1d",   # torch.nn / F built-ins
               "attention_probs", "attention_values"},        # Attention.attend's two halves
    "agent_encoder": {"level_lengths", "interpolation_matrix", "fpn_suffix_starts"},
    "llm": {"load_llm_tensors"},                     # LLMStack.load_tensors as a function
    "model": {"MEMORY_KEYS"},
}
TORCH_ONLY = {
    "layers": {"set_sync_batchnorm"},                # DDP
    "model": {"to_tensors"},                         # numpy -> torch
}
TORCH_BUILTIN = {("layers", "Conv1d"): "torch.nn.Conv1d"}   # pmjax class mirroring torch.nn's


def _modules(name):
    return importlib.import_module(f"pmjax.{name}"), importlib.import_module(f"pmtorch.{name}")


def _params(fn, drop):
    """[(name, default)] of fn's parameters without self and `drop`."""
    out = []
    for p in inspect.signature(fn).parameters.values():
        if p.name == "self" or p.name in drop or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        out.append((p.name, None if p.default is p.empty else repr(p.default)))
    return out


def _own(cls, name):
    """cls's method `name` if the project defines it (not inherited from torch / flax)."""
    for c in cls.__mro__:
        if name in c.__dict__:
            return c.__dict__[name] if c.__module__.split(".")[0] in ("pmjax", "pmtorch") else None
    return None


def _methods(cls):
    return {n for c in cls.__mro__ if c.__module__.split(".")[0] in ("pmjax", "pmtorch")
            for n, v in c.__dict__.items() if callable(v) and not n.startswith("_")}


def _pairs():
    for f in FILES:
        j, t = _modules(f)
        for name in sorted(set(j.__all__) & set(t.__all__)):
            yield f, name, getattr(j, name), getattr(t, name)


@pytest.mark.parametrize("f", FILES)
def test_same_public_names(f):
    j, t = _modules(f)
    assert set(j.__all__) - set(t.__all__) == JAX_ONLY.get(f, set()), f
    assert set(t.__all__) - set(j.__all__) == TORCH_ONLY.get(f, set()), f


def _check(jfn, tfn, where):
    a = _params(jfn, JAX_EXTRA | JAX_INIT)
    b = _params(tfn, TORCH_EXTRA)
    assert a == b, f"{where}: pmjax {a} != pmtorch {b}"


def test_same_signatures():
    checked = 0
    for f, name, jobj, tobj in _pairs():
        if not inspect.isclass(jobj):
            if callable(jobj):
                _check(jobj, tobj, f"{f}.{name}")
                checked += 1
            continue
        for jm, tm in (("__init__", "__init__"), ("__call__", "forward")):
            jfn, tfn = _own(jobj, jm), _own(tobj, tm)
            if not hasattr(tobj, tm):                     # not a module (Forecaster)
                assert jfn is None, f"{f}.{name}.{jm}"
                continue
            if jfn is None or tfn is None:   # torch's own (BatchNorm1d): pmjax keeps its prefix
                base = getattr(tobj, tm)
                a = _params(getattr(jobj, jm), JAX_EXTRA | JAX_INIT)
                assert a == _params(base, TORCH_EXTRA)[:len(a)], f"{f}.{name}.{jm}"
            else:
                _check(jfn, tfn, f"{f}.{name}.{jm}")
            checked += 1
        for m in sorted((_methods(jobj) & _methods(tobj)) - {"forward", "train"}):
            _check(getattr(jobj, m), getattr(tobj, m), f"{f}.{name}.{m}")
            checked += 1
    import torch

    from pmjax.layers import Conv1d
    a = _params(Conv1d.__init__, JAX_EXTRA)
    b = [p for p in _params(torch.nn.Conv1d.__init__, set()) if p[0] in dict(a)]
    assert a == b, f"Conv1d: {a} != torch.nn.Conv1d {b}"
    assert checked > 50


def test_a_swapped_argument_fails():
    """The comparison sees an argument order swap (the test's own sensitivity)."""
    def ref(x, mem, cur_pose, mem_pose, kv_valid=None):
        pass

    def swapped(x, mem, mem_pose, cur_pose, kv_valid=None, *, key=None):
        pass

    with pytest.raises(AssertionError):
        _check(swapped, ref, "swap")


# --------------------------------------------------------------- return structure
def _tree(v):
    """Outputs as a tree of shapes: arrays -> shape tuples, None kept, dicts by key."""
    if v is None:
        return None
    if isinstance(v, dict):
        return {k: _tree(x) for k, x in sorted(v.items())}
    if isinstance(v, (tuple, list)):
        return tuple(_tree(x) for x in v)
    return tuple(int(d) for d in v.shape)


def _cases(cfg):
    """(name, pmjax builder, pmtorch builder, numpy inputs, pmtorch layout of the inputs)."""
    m, llm, D = cfg.model, cfg.llm, cfg.model.embed_dim
    rng = np.random.default_rng(0)
    a = lambda *s: rng.normal(size=s).astype(np.float32)
    ch = lambda x: x.transpose(0, 2, 1)                     # (n, L, C) -> pmtorch's (n, C, L)
    yield ("Mlp", lambda j: j.layers.Mlp(4, 8, 6, rngs=j.R), lambda t: t.layers.Mlp(4, 8, 6), (a(2, 3, 4),))
    yield ("Attention", lambda j: j.layers.Attention(8, 2, rngs=j.R), lambda t: t.layers.Attention(8, 2),
           (a(2, 3, 8), a(2, 5, 8)))
    yield ("Block", lambda j: j.layers.Block(8, 2, rngs=j.R), lambda t: t.layers.Block(8, 2), (a(2, 3, 8),))
    yield ("PointMlp", lambda j: j.lane_encoder.PointMlp(3, 8, 6, 0.1, 1e-5, rngs=j.R),
           lambda t: t.lane_encoder.PointMlp(3, 8, 6, 0.1, 1e-5), (a(4, 5, 3),))
    yield ("LaneEncoder", lambda j: j.lane_encoder.LaneEncoder(m, rngs=j.R),
           lambda t: t.lane_encoder.LaneEncoder(m), (a(4, 5, m.lane_in_chans),))
    yield ("Downsample", lambda j: j.agent_encoder.Downsample(8, 1e-5, rngs=j.R),
           lambda t: t.agent_encoder.Downsample(8, 1e-5), (a(3, 7, 8),))
    for down in (True, False):
        args = (8, 1, 2, 3, 2.0, [0.0], down, False, 0.0, 0.0, 1e-5)
        yield (f"AgentLevel{down}", lambda j, args=args: j.agent_encoder.AgentLevel(*args, rngs=j.R),
               lambda t, args=args: t.agent_encoder.AgentLevel(*args), (a(3, 7, 8),))
    yield ("AgentEncoder", lambda j: j.agent_encoder.AgentEncoder(m, rngs=j.R),
           lambda t: t.agent_encoder.AgentEncoder(m), (a(3, 30, m.agent_in_chans),), ch)
    E = 2 * m.pose_dim * m.pose_frequencies
    yield ("MLN", lambda j: j.stream.MLN(D, E, 1e-5, rngs=j.R), lambda t: t.stream.MLN(D, E, 1e-5),
           (a(2, 3, D), a(2, E)))
    ib = (D, 4, 2.0, False, 0.0, 0.0, 0.0, 1e-5)
    yield ("InterBlock", lambda j: j.stream.InterBlock(*ib, rngs=j.R), lambda t: t.stream.InterBlock(*ib),
           (a(2, 3, D), a(2, 5, D)))
    yield ("InteractionModule", lambda j: j.stream.InteractionModule(m, rngs=j.R),
           lambda t: t.stream.InteractionModule(m), (a(2, 3, D), a(2, 5, D), a(2, 4), a(2, 4)))
    yield ("PredictionHead", lambda j: j.decoder.PredictionHead(D, 6, rngs=j.R),
           lambda t: t.decoder.PredictionHead(D, 6), (a(2, 3, D),))
    yield ("MultimodalDecoder", lambda j: j.decoder.MultimodalDecoder(D, 6, 60, rngs=j.R),
           lambda t: t.decoder.MultimodalDecoder(D, 6, 60), (a(2, D),))
    yield ("DensePredictor", lambda j: j.decoder.DensePredictor(D, 60, rngs=j.R),
           lambda t: t.decoder.DensePredictor(D, 60), (a(2, 3, D),))
    H = llm.hidden_size
    yield ("DecoderLayer", lambda j: j.llm.DecoderLayer(llm, rngs=j.R), lambda t: t.llm.DecoderLayer(llm),
           (a(2, 5, H),))
    yield ("LLMStack", lambda j: j.llm.LLMStack(llm, rngs=j.R), lambda t: t.llm.LLMStack(llm), (a(2, 5, H),))


class _Jax:
    def __init__(self):
        from flax import nnx

        for f in FILES:
            setattr(self, f, importlib.import_module(f"pmjax.{f}"))
        self.R = nnx.Rngs(0)


class _Torch:
    def __init__(self):
        for f in FILES:
            setattr(self, f, importlib.import_module(f"pmtorch.{f}"))


def _jax_shapes(module, *args, **kw):
    import jax
    from flax import nnx

    graphdef, state = nnx.split(module)
    return _tree(jax.eval_shape(lambda s, *a: nnx.merge(graphdef, s)(*a, **kw), state, *args))


def test_same_return_structure():
    import torch

    cfg = load_config("tiny")
    J, T = _Jax(), _Torch()
    for case in _cases(cfg):
        name, bj, bt, args = case[:4]
        layout = case[4] if len(case) > 4 else (lambda x: x)
        with torch.no_grad():
            want = _tree(bt(T).eval()(*[torch.from_numpy(np.ascontiguousarray(layout(args[0])))]
                                       + [torch.from_numpy(x) for x in args[1:]]))
        got = _jax_shapes(bj(J), *args)
        assert got == want, f"{name}: pmjax {got} != pmtorch {want}"


def test_same_model_return_structure():
    """PanguMotion: (outputs, memory) on the first frame, with memory, with need_memory=False,
    and the taps (parity check)."""
    import jax
    import torch
    from flax import nnx

    from pmcore.contract import frame
    from pmjax.model import PanguMotion as JaxModel
    from pmjax.testing import random_batch
    from pmtorch.model import PanguMotion as TorchModel

    cfg = load_config("tiny")
    b = random_batch(cfg, B=2, N=8, M=16, seed=1, G=2)
    f0, f1 = ({k: v for k, v in frame(b, g).items() if v.dtype.kind not in "US"} for g in (0, 1))
    t = TorchModel(cfg).eval()
    with torch.no_grad():
        out, mem = t(f0)
        want = _tree(((out, mem), t(f1, mem), t(f1, mem, need_memory=False),
                      t(f1, mem, taps=True)[0]["taps"]))
    graphdef, state = nnx.split(JaxModel(cfg, rngs=nnx.Rngs(0)))

    def run(s):
        m = nnx.merge(graphdef, s)
        out, mem = m(f0)
        return (out, mem), m(f1, mem), m(f1, mem, need_memory=False), m(f1, mem, taps=True)[0]["taps"]

    got = _tree(jax.eval_shape(run, state))
    assert got == want
