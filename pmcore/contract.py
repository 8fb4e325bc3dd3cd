"""The written contracts between pmcore and the twins: preprocessed scenario and batch layouts.

Shape letters (STYLE.md): G sub-scenes (frames) per clip, B batch, N agents, M lanes, P points per
lane, T history steps, F future steps, A all actors of a raw scenario, L all lanes of a raw
scenario, S total time slots of a raw scenario. Masks are `*_valid`, True meaning real data.

A *sample* is what `pmcore.dataset.SceneDataset[i]` returns: every BATCH_FIELDS array without the
B axis, i.e. (G, N, ...) with N and M the sample's own maxima over its G sub-scenes, plus the
META_FIELDS as Python strings. A *batch* is what `pmcore.batching.collate` returns: the arrays
stacked to (G, B, ...) with N and M padded to their bucket, plus META_FIELDS as NumPy unicode
arrays of shape (B,). The frame axis comes first so a clip is a loop (or `lax.scan`) over axis 0
and data parallelism shards axis 1.
"""

from __future__ import annotations

import numpy as np

from pmcore.errors import UserError

__all__ = [
    "SCENARIO_FIELDS", "BATCH_FIELDS", "TARGET_FIELDS", "META_FIELDS", "ContractError",
    "validate_scenario", "validate_sample", "validate_batch", "model_arrays", "frame",
]


class ContractError(UserError, ValueError):
    """An array that breaks a written contract (wrong name, shape or dtype)."""


# Preprocessed scenario, one `.npz` per scenario (pmcore.preprocess). Read with allow_pickle=False.
SCENARIO_FIELDS: dict[str, tuple[str, str]] = {
    "x_positions": ("A S 2", "float32"),       # global positions, 0 where invalid
    "x_angles": ("A S", "float32"),            # global heading (rad)
    "x_velocity": ("A S", "float32"),          # speed |(vx, vy)| (m/s)
    "x_valid": ("A S", "bool"),                # observation present
    "x_attr": ("A 3", "uint8"),                # [fine type, object_category, combined type]
    "agent_ids": ("A", "str"),                 # track ids, in order of first appearance
    "focal_idx": ("", "int64"),
    "scored_idx": ("_", "int64"),              # any length
    "lane_positions": ("L P 2", "float32"),    # centreline points (compute_midpoint_line)
    "lane_attr": ("L 3", "float32"),           # [lane type, width, is_intersection]
    "scenario_id": ("", "str"),
    "city": ("", "str"),
    "split": ("", "str"),                      # train / val / test
    "num_observed": ("", "int64"),             # steps that hold observations (50 for test)
}

# Per-sub-scene arrays delivered to the model and loss, with the batch axis B.
BATCH_FIELDS: dict[str, tuple[str, str]] = {
    "x_positions": ("G B N T 2", "float32"),   # local positions (not a model input; plots)
    "x_positions_diff": ("G B N T 2", "float32"),
    "x_velocity_diff": ("G B N T", "float32"),
    "x_angles": ("G B N T", "float32"),        # local heading
    "x_valid": ("G B N T", "bool"),
    "x_key_valid": ("G B N", "bool"),          # real agent (any valid history step)
    "x_centers": ("G B N 2", "float32"),       # local position at the current step
    "x_type": ("G B N", "int32"),              # combined type 0..3 (padding: 0)
    "lane_positions": ("G B M P 2", "float32"),
    "lane_centers": ("G B M 2", "float32"),
    "lane_angles": ("G B M", "float32"),
    "lane_valid": ("G B M P", "bool"),
    "lane_key_valid": ("G B M", "bool"),
    "origin": ("G B 2", "float32"),            # focal global position at the current step
    "theta": ("G B", "float32"),               # focal global heading at the current step
    "timestamp": ("G B", "float32"),           # current time (s)
    "target": ("G B N F 2", "float32"),        # future displacement from own current position
    "target_valid": ("G B N F", "bool"),
}
# Absent on the test split.
TARGET_FIELDS = ("target", "target_valid")
# Strings, one per scenario.
META_FIELDS = ("scenario_id", "focal_track_id", "city", "split")


def _check(name: str, arr, letters: str, dtype: str, dims: dict[str, int], where: str):
    if dtype == "str":
        if not isinstance(arr, np.ndarray) or arr.dtype.kind != "U":
            raise ContractError(f"{where}: {name} must be a unicode array, got {type(arr).__name__}"
                                f" {getattr(arr, 'dtype', '')}")
    else:
        if not isinstance(arr, np.ndarray):
            raise ContractError(f"{where}: {name} must be a numpy array, got {type(arr).__name__}")
        if arr.dtype != np.dtype(dtype):
            raise ContractError(f"{where}: {name} has dtype {arr.dtype}, expected {dtype}")
    axes = letters.split()
    if axes == ["_"]:
        if arr.ndim != 1:
            raise ContractError(f"{where}: {name} must be 1-D, got shape {arr.shape}")
        return
    if arr.ndim != len(axes):
        raise ContractError(f"{where}: {name} has shape {arr.shape}, expected ({letters})")
    for ax, size in zip(axes, arr.shape):
        if ax.isdigit():
            if int(ax) != size:
                raise ContractError(f"{where}: {name} has shape {arr.shape}, expected ({letters})")
        elif dims.setdefault(ax, size) != size:
            raise ContractError(
                f"{where}: {name} axis {ax} is {size}, but other fields have {ax}={dims[ax]}")


def validate_scenario(d: dict, where: str = "scenario") -> dict[str, int]:
    """Checks a preprocessed scenario dict against SCENARIO_FIELDS; returns the axis sizes."""
    missing = sorted(set(SCENARIO_FIELDS) - set(d))
    extra = sorted(set(d) - set(SCENARIO_FIELDS))
    if missing or extra:
        raise ContractError(f"{where}: missing fields {missing}, unexpected fields {extra}")
    dims: dict[str, int] = {}
    for name, (letters, dtype) in SCENARIO_FIELDS.items():
        _check(name, d[name], letters, dtype, dims, where)
    return dims


def _validate_arrays(d: dict, where: str, drop_axes: tuple[str, ...], dims=None) -> dict[str, int]:
    has_target = "target" in d
    want = {k: v for k, v in BATCH_FIELDS.items() if has_target or k not in TARGET_FIELDS}
    got = {k for k in d if k not in META_FIELDS}
    missing = sorted(set(want) - got)
    extra = sorted(got - set(want))
    if missing or extra:
        raise ContractError(f"{where}: missing fields {missing}, unexpected fields {extra}")
    dims = dict(dims or {})
    for name, (letters, dtype) in want.items():
        letters = " ".join(a for a in letters.split() if a not in drop_axes)
        _check(name, d[name], letters, dtype, dims, where)
    return dims


def validate_sample(d: dict, where: str = "sample") -> dict[str, int]:
    """Checks one dataset sample: BATCH_FIELDS without the B axis, META_FIELDS as str."""
    for m in META_FIELDS:
        if not isinstance(d.get(m), str):
            raise ContractError(f"{where}: {m} must be a str")
    return _validate_arrays(d, where, drop_axes=("B",))


def validate_batch(d: dict, where: str = "batch") -> dict[str, int]:
    """Checks a collated batch: (G, B, ...) arrays and (B,) unicode META_FIELDS."""
    dims = _validate_arrays(d, where, drop_axes=())
    for m in META_FIELDS:
        _check(m, d.get(m), "B", "str", dims, where)
    return dims


def model_arrays(batch: dict) -> dict[str, np.ndarray]:
    """The numeric arrays of a batch (drops the string META_FIELDS)."""
    return {k: v for k, v in batch.items() if k not in META_FIELDS}


def frame(arrays: dict, g: int) -> dict:
    """Sub-scene g of a batch of (G, B, ...) arrays: the same dict with axis 0 indexed."""
    return {k: v[g] for k, v in arrays.items() if k not in META_FIELDS}
