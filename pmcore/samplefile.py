"""Built samples on disk: one `.pms` file per scenario, read with one `read` and no per-field
Python parsing.

`pmcore preprocess` builds each scenario's sample (pmcore.dataset.make_subscenes: the G
sub-scenes, (G, N, ...) arrays and META_FIELDS) once and writes it next to the scenario's
`.npz`; `SceneDataset` then reads samples instead of rebuilding them every epoch.

Layout (little-endian, no pickle):
  bytes 0..7    MAGIC b"PMSAMPLE"
  bytes 8..11   uint32 header length H
  bytes 12..    the JSON header: {"version", "meta": {META_FIELDS: str},
                "fields": [[name, dtype, shape, offset], ...]}, padded with spaces so that the
                body starts at a multiple of 64
  body          the arrays' bytes, C order, each at its `offset` (from the body start,
                multiples of 8)

The index of a tree records once the data settings its samples were built with
(`sample_settings`), so that a config with other sub-scene settings rebuilds samples from the
`.npz` instead of reading ones built for another config (pmcore.dataset.SceneDataset).
"""

from __future__ import annotations

import json
import math
import os
import struct
from pathlib import Path

import numpy as np

from .contract import BATCH_FIELDS, META_FIELDS, TARGET_FIELDS, ContractError

__all__ = ["MAGIC", "SAMPLE_VERSION", "SUFFIX", "sample_settings", "write_sample",
           "read_sample", "encode_sample", "decode_sample"]

MAGIC = b"PMSAMPLE"
SAMPLE_VERSION = 1
SUFFIX = ".pms"
_ALIGN_BODY, _ALIGN_FIELD = 64, 8
# per field: its dtype and its number of axes without B (the contract a decoded field must meet)
_WANT = {k: (np.dtype(d), len(letters.split()) - 1) for k, (letters, d) in BATCH_FIELDS.items()}
_NAMES = {True: tuple(BATCH_FIELDS),
          False: tuple(k for k in BATCH_FIELDS if k not in TARGET_FIELDS)}
# the DataConfig fields that make_subscenes reads (a sample depends on these and the scenario)
_SETTINGS = ("history_steps", "future_steps", "split_points", "observed_steps", "total_steps",
             "step_seconds", "lane_points", "agent_radius", "lane_box", "outlier_distance")


def sample_settings(cfg) -> dict:
    """The data settings a built sample depends on, as JSON values."""
    cfg = getattr(cfg, "data", cfg)
    return {k: (list(v) if isinstance(v, tuple) else v)
            for k, v in ((k, getattr(cfg, k)) for k in _SETTINGS)}


def encode_sample(sample: dict) -> bytes:
    """A sample (make_subscenes output) as the bytes of one `.pms` file."""
    fields, off = [], 0
    arrays = []
    for name in BATCH_FIELDS:
        if name not in sample:
            continue
        a = np.ascontiguousarray(sample[name])
        fields.append([name, a.dtype.str, list(a.shape), off])
        arrays.append((off, a))
        off += -(-a.nbytes // _ALIGN_FIELD) * _ALIGN_FIELD
    header = json.dumps({"version": SAMPLE_VERSION,
                         "meta": {m: str(sample[m]) for m in META_FIELDS},
                         "fields": fields}, separators=(",", ":")).encode()
    start = 12 + len(header)
    pad = -start % _ALIGN_BODY
    header += b" " * pad
    body = bytearray(off)
    for o, a in arrays:
        body[o:o + a.nbytes] = a.tobytes()
    return MAGIC + struct.pack("<I", len(header)) + header + bytes(body)


def decode_sample(buf, where: str = "sample") -> dict:
    """The sample held by the bytes of a `.pms` file (arrays are views of `buf`). The fields,
    dtypes and ranks are checked against contract.BATCH_FIELDS (the axis sizes were checked
    when the file was written)."""
    if bytes(buf[:8]) != MAGIC:
        raise ContractError(f"{where}: not a pmcore sample file (re-run pmcore preprocess)")
    (h,) = struct.unpack_from("<I", buf, 8)
    try:
        head = json.loads(bytes(buf[12:12 + h]))
    except ValueError as e:
        raise ContractError(f"{where}: damaged sample header ({e}); re-run pmcore preprocess") \
            from None
    if head.get("version") != SAMPLE_VERSION:
        raise ContractError(f"{where}: sample format {head.get('version')}, this pmcore reads "
                            f"{SAMPLE_VERSION}; re-run pmcore preprocess")
    body = 12 + h
    out = {}
    names = tuple(f[0] for f in head["fields"])
    if names != _NAMES["target" in names]:
        raise ContractError(f"{where}: sample fields {list(names)} are not contract.BATCH_FIELDS;"
                            " re-run pmcore preprocess")
    for name, dtype, shape, off in head["fields"]:
        dt = np.dtype(dtype)
        if (dt, len(shape)) != _WANT[name]:
            raise ContractError(f"{where}: {name} is {dt} of shape {shape}, the contract says "
                                f"{BATCH_FIELDS[name]}; re-run pmcore preprocess")
        count = math.prod(shape)
        if body + off + count * dt.itemsize > len(buf):
            raise ContractError(f"{where}: truncated sample file ({name}); re-run pmcore "
                                "preprocess")
        out[name] = np.frombuffer(buf, dt, count, body + off).reshape(shape)
    out.update(head["meta"])
    return out


def write_sample(path: str | Path, sample: dict) -> None:
    """Writes a sample atomically (tmp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(encode_sample(sample))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def read_sample(path: str | Path) -> dict:
    """A sample from its `.pms` file: one read into a writable buffer, arrays as views."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        buf = bytearray(size)
        if f.readinto(buf) != size:
            raise ContractError(f"{path}: short read; re-run pmcore preprocess")
    return decode_sample(buf, where=str(path))
