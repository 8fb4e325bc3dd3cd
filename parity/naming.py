"""pmtorch state_dict key <-> pmjax nnx state path: one table keyed by layer type.

The torch module tree gives each key's layer type; the table gives the jax leaf name and the
transform. A module path maps by the list-index rule `a.0.b` <-> ('a', 0, 'b').

    layer type   torch leaf            jax leaf   transform
    Linear       weight (O, I)         kernel     (I, O) = transpose
                 bias                  bias
    Conv1d       weight (O, I, K)      kernel     (K, I, O) = transpose(2, 1, 0)
                 bias                  bias
    LayerNorm    weight, bias          scale, bias
    BatchNorm    weight, bias          scale, bias
                 running_mean/var      mean, var  (BatchStat)
                 num_batches_tracked   -          torch only (unused with a set momentum)
    RMSNorm      weight                scale      (Frozen)
    Parameter    <name> (bare)         <name>

Variable kinds are checked too: a trainable torch parameter is an nnx.Param, a frozen one
(requires_grad False) a pmjax.layers.Frozen, a buffer an nnx.BatchStat. Both converters are
strict: every target leaf is assigned exactly once, shapes and dtypes are checked, and missing
or unexpected keys raise NamingError naming them.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pmcore.errors import UserError

__all__ = ["NamingError", "TABLE", "Entry", "layer_type", "torch_key_to_jax_path",
           "jax_path_to_torch_key", "key_table", "torch_to_jax", "jax_to_torch", "TORCH_ONLY"]

TORCH_ONLY = "torch_only"
_T = "transpose"
_CONV = "conv"
_ID = "identity"

# layer type -> {torch leaf: (jax leaf, transform)}
TABLE: dict[str, dict[str, tuple[str | None, str]]] = {
    "Linear": {"weight": ("kernel", _T), "bias": ("bias", _ID)},
    "Conv1d": {"weight": ("kernel", _CONV), "bias": ("bias", _ID)},
    "LayerNorm": {"weight": ("scale", _ID), "bias": ("bias", _ID)},
    "BatchNorm": {"weight": ("scale", _ID), "bias": ("bias", _ID), "running_mean": ("mean", _ID),
                  "running_var": ("var", _ID), "num_batches_tracked": (None, TORCH_ONLY)},
    "RMSNorm": {"weight": ("scale", _ID)},
}


class NamingError(UserError, ValueError):
    """A key, path, shape or dtype that the table cannot map."""


@dataclasses.dataclass(frozen=True)
class Entry:
    """One torch key: its jax path (None for torch-only buffers), transform and kind
    ("param", "frozen" or "buffer")."""

    path: tuple | None
    transform: str
    kind: str


def layer_type(module) -> str | None:
    """The table row of a torch module, or None (its direct parameters are bare Parameters)."""
    from torch import nn

    from pmtorch.llm import RMSNorm

    if isinstance(module, nn.Linear):
        return "Linear"
    if isinstance(module, nn.Conv1d):
        return "Conv1d"
    if isinstance(module, nn.LayerNorm):
        return "LayerNorm"
    if isinstance(module, nn.modules.batchnorm._BatchNorm):
        return "BatchNorm"
    if isinstance(module, RMSNorm):
        return "RMSNorm"
    return None


def _module_path(prefix: str) -> tuple:
    return tuple(int(p) if p.isdigit() else p for p in prefix.split(".") if p)


def torch_key_to_jax_path(key: str, ltype: str | None) -> tuple[tuple | None, str]:
    """('a.0.fc1.weight', 'Linear') -> (('a', 0, 'fc1', 'kernel'), 'transpose')."""
    prefix, _, leaf = key.rpartition(".")
    if ltype is None:
        return _module_path(prefix) + (leaf,), _ID
    try:
        jleaf, tf = TABLE[ltype][leaf]
    except KeyError:
        raise NamingError(f"{key}: no table entry for leaf {leaf!r} of a {ltype}") from None
    return (None if jleaf is None else _module_path(prefix) + (jleaf,)), tf


def jax_path_to_torch_key(path: tuple, ltype: str | None) -> str:
    """(('a', 0, 'fc1', 'kernel'), 'Linear') -> 'a.0.fc1.weight'."""
    *mod, jleaf = path
    prefix = ".".join(str(p) for p in mod)
    if ltype is None:
        leaf = jleaf
    else:
        inv = {j: t for t, (j, _) in TABLE[ltype].items() if j is not None}
        if jleaf not in inv:
            raise NamingError(f"{path}: no table entry for jax leaf {jleaf!r} of a {ltype}")
        leaf = inv[jleaf]
    return f"{prefix}.{leaf}" if prefix else leaf


def key_table(torch_model) -> dict[str, Entry]:
    """Every state_dict key of `torch_model` -> Entry, from the module types."""
    out: dict[str, Entry] = {}
    for mname, mod in torch_model.named_modules():
        ltype = layer_type(mod)
        pre = f"{mname}." if mname else ""
        for leaf, p in mod.named_parameters(recurse=False):
            path, tf = torch_key_to_jax_path(pre + leaf, ltype)
            out[pre + leaf] = Entry(path, tf, "param" if p.requires_grad else "frozen")
        for leaf, b in mod.named_buffers(recurse=False):
            if leaf in mod._non_persistent_buffers_set:
                continue
            if ltype is None:
                raise NamingError(f"{pre + leaf}: a buffer of a {type(mod).__name__}, "
                                  "which the table does not know")
            path, tf = torch_key_to_jax_path(pre + leaf, ltype)
            out[pre + leaf] = Entry(path, tf, "buffer")
    return out


def _forward(a: np.ndarray, tf: str) -> np.ndarray:
    return a.T if tf == _T else a.transpose(2, 1, 0) if tf == _CONV else a


_backward = _forward  # both transforms are involutions


def _kind_of(var) -> str:
    from flax import nnx

    from pmjax.layers import Frozen

    if isinstance(var, Frozen):
        return "frozen"
    if isinstance(var, nnx.BatchStat):
        return "buffer"
    if isinstance(var, nnx.Param):
        return "param"
    return type(var).__name__


def _jax_leaves(jax_model) -> dict[tuple, object]:
    """The pmjax model's state leaves that have a pmtorch counterpart (not its RNG state, not
    the FrozenCopy arrays pmjax.fast derives from its kernels)."""
    from flax import nnx

    from pmjax.layers import FrozenCopy

    return {tuple(p): v for p, v in nnx.to_flat_state(nnx.state(jax_model))
            if not isinstance(v, (nnx.RngState, FrozenCopy))}


def _check_sets(src: set, want: set, what_src: str, what_want: str) -> None:
    missing, extra = sorted(want - src, key=str), sorted(src - want, key=str)
    if missing or extra:
        raise NamingError(f"{what_src} vs {what_want}: missing {missing[:20]}"
                          f"{' ...' if len(missing) > 20 else ''}; unexpected {extra[:20]}"
                          f"{' ...' if len(extra) > 20 else ''}")


def torch_to_jax(torch_model, jax_model, state_dict: dict | None = None) -> dict:
    """Assigns `state_dict` (default: torch_model's) into jax_model in place; returns the
    torch-only buffers {key: array} (BatchNorm num_batches_tracked) for the way back."""
    import jax.numpy as jnp
    from flax import nnx

    table = key_table(torch_model)
    sd = torch_model.state_dict() if state_dict is None else state_dict
    _check_sets(set(sd), set(table), "torch state_dict keys", "pmtorch model keys")
    leaves = _jax_leaves(jax_model)
    mapped = {e.path: k for k, e in table.items() if e.path is not None}
    _check_sets(set(mapped), set(leaves), "mapped pmtorch keys", "pmjax state paths")
    state = nnx.state(jax_model)
    flat = dict((tuple(p), v) for p, v in nnx.to_flat_state(state))
    torch_only = {}
    for key, e in table.items():
        a = sd[key].detach().cpu().numpy() if hasattr(sd[key], "detach") else np.asarray(sd[key])
        if e.path is None:
            torch_only[key] = a.copy()
            continue
        var = flat[e.path]
        if _kind_of(var) != e.kind:
            raise NamingError(f"{key} is a torch {e.kind} but {e.path} is a {_kind_of(var)}")
        val = np.ascontiguousarray(_forward(a, e.transform))
        cur = var.get_value()
        if tuple(val.shape) != tuple(cur.shape) or val.dtype != cur.dtype:
            raise NamingError(f"{key} {a.shape} {a.dtype} -> {e.path}: expected "
                              f"{tuple(cur.shape)} {cur.dtype}, got {val.shape} {val.dtype}")
        var.set_value(jnp.asarray(val))  # float32 / int: exact
    nnx.update(jax_model, state)
    from pmjax.fast import refresh

    refresh(jax_model)   # the fast paths' copies derived from the kernels
    return torch_only


def jax_to_torch(jax_model, torch_model, torch_only: dict | None = None,
                 load: bool = True) -> dict:
    """jax_model's leaves as a torch state_dict for torch_model (loaded with strict=True when
    `load`); torch-only buffers come from `torch_only` or are zero."""
    import torch

    table = key_table(torch_model)
    leaves = _jax_leaves(jax_model)
    mapped = {e.path: k for k, e in table.items() if e.path is not None}
    _check_sets(set(leaves), set(mapped), "pmjax state paths", "mapped pmtorch keys")
    ref = torch_model.state_dict()
    sd = {}
    for key, e in table.items():
        if e.path is None:
            v = (torch_only or {}).get(key)
            sd[key] = torch.zeros_like(ref[key]) if v is None else torch.as_tensor(np.asarray(v))
            continue
        var = leaves[e.path]
        if _kind_of(var) != e.kind:
            raise NamingError(f"{e.path} is a {_kind_of(var)} but {key} is a torch {e.kind}")
        a = np.ascontiguousarray(_backward(np.asarray(var.get_value()), e.transform))
        want = ref[key]
        if tuple(a.shape) != tuple(want.shape) or str(a.dtype) != str(want.dtype).removeprefix("torch."):
            raise NamingError(f"{e.path} -> {key}: expected {tuple(want.shape)} {want.dtype}, "
                              f"got {a.shape} {a.dtype}")
        sd[key] = torch.from_numpy(a.copy())
    if load:
        torch_model.load_state_dict(sd, strict=True)
    return sd
