"""The continuous-scene reorganisation (UPSTREAM_SPEC A.3) and the scenario dataset.

One preprocessed scenario (contract.SCENARIO_FIELDS: A actors, S slots, L lanes, P points)
becomes one *sample*: G sub-scenes, one per `data.split_points` entry s, each re-centred on the
focal agent's pose at its current step s - 1, stacked to (G, N, ...) / (G, M, ...) with N and M
the maxima over the G sub-scenes (padding 0 / False), plus the META_FIELDS as str.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .config import DataConfig
from .contract import ContractError, validate_sample

__all__ = ["make_subscenes", "subscene", "wrap_angle", "has_targets", "SceneDataset",
           "load_scenario_npz"]

_TWO_PI = np.float32(2 * np.pi)
_PI = np.float32(np.pi)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """((a + pi) mod 2 pi) - pi, elementwise, in a's dtype."""
    return np.mod(a + _PI, _TWO_PI) - _PI


def has_targets(scenario: dict, cfg: DataConfig) -> bool:
    """Whether every sub-scene's future window [s, s + F) is observed (False on the test split)."""
    return int(scenario["num_observed"]) >= cfg.split_points[-1] + cfg.future_steps


def _pair_diff(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """x (N, T, ...) -> x_t - x_{t-1} where steps t-1 and t are both valid, else 0; step 0 is 0."""
    out = np.zeros_like(x)
    pair = valid[:, 1:] & valid[:, :-1]                      # (N, T-1)
    d = x[:, 1:] - x[:, :-1]
    if x.ndim == 3:
        pair = pair[..., None]
    out[:, 1:] = np.where(pair, d, 0)
    return out


def subscene(scenario: dict, cfg: DataConfig, s: int, with_targets: bool,
             return_agents: bool = False):
    """Sub-scene with split point s: arrays (N, ...) / (M, ...) of one frame, no padding.

    return_agents: also return the (N,) int64 scenario actor indices of its agents (focal first).
    """
    T, F = cfg.history_steps, cfg.future_steps
    cur = s - 1
    pos_all = scenario["x_positions"]                        # (A, S, 2)
    valid_all = scenario["x_valid"]                          # (A, S)
    focal = int(scenario["focal_idx"])
    origin = pos_all[focal, cur].astype(np.float32)          # (2,)
    theta = np.float32(scenario["x_angles"][focal, cur])
    c, sn = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -sn], [sn, c]], dtype=np.float32)    # p_local = (p - origin) @ rot

    # Agents: focal first, then actors valid at s-1 inside the radius, in original order.
    dist = np.linalg.norm(pos_all[:, cur] - origin, axis=-1)
    cand = valid_all[:, cur] & (dist < cfg.agent_radius)
    cand[focal] = False
    idx = np.concatenate([[focal], np.flatnonzero(cand)])   # (N0,)

    end = s + F if with_targets else s
    win = slice(s - T, end)
    valid = valid_all[idx, win]                              # (N0, W)
    pos = np.where(valid[..., None], (pos_all[idx, win] - origin) @ rot, 0).astype(np.float32)
    ang = np.where(valid, wrap_angle(scenario["x_angles"][idx, win] - theta), 0).astype(np.float32)
    vel = scenario["x_velocity"][idx, win].astype(np.float32)

    # Lanes: centre / angle from the two middle points, box validity, keep any-valid, zero invalid.
    P = cfg.lane_points
    lanes = (scenario["lane_positions"] - origin) @ rot      # (L, P, 2)
    if lanes.shape[1] != P:
        raise ContractError(f"lane_positions has {lanes.shape[1]} points, data.lane_points={P}")
    a, b = P // 2 - 1, P // 2
    lane_centers = (lanes[:, a] + lanes[:, b]) / 2           # (L, 2)
    dl = lanes[:, b] - lanes[:, a]
    lane_angles = np.arctan2(dl[:, 1], dl[:, 0])             # (L,)
    lane_valid = (np.abs(lanes[..., 0]) < cfg.lane_box) & (np.abs(lanes[..., 1]) < cfg.lane_box)
    keep = lane_valid.any(-1)
    lane_valid = lane_valid[keep]                            # (M, P)
    lanes = np.where(lane_valid[..., None], lanes[keep], 0).astype(np.float32)

    # Outliers: distance from the current position to the nearest kept lane point (zeros included).
    ctr = pos[:, T - 1]                                      # (N0, 2)
    pts = lanes.reshape(-1, 2)                               # (M P, 2)
    if len(pts):
        d2 = ((ctr[:, None, :] - pts[None]) ** 2).sum(-1).min(-1)
        near = np.sqrt(d2) < cfg.outlier_distance
    else:  # no lane to measure against: nothing passes the rule (upstream would fail)
        near = np.zeros(len(idx), bool)
    near[0] = True
    sel = np.flatnonzero(near)
    idx, valid, pos, ang, vel, ctr = idx[sel], valid[sel], pos[sel], ang[sel], vel[sel], ctr[sel]

    hv = valid[:, :T]
    out = {
        "x_positions": pos[:, :T],
        "x_positions_diff": _pair_diff(pos[:, :T], hv),
        "x_velocity_diff": _pair_diff(vel[:, :T], hv),
        "x_angles": ang[:, :T],
        "x_valid": hv,
        "x_key_valid": hv.any(-1),
        "x_centers": ctr,
        "x_type": scenario["x_attr"][idx, 2].astype(np.int32),
        "lane_positions": lanes,
        "lane_centers": lane_centers[keep].astype(np.float32),
        "lane_angles": lane_angles[keep].astype(np.float32),
        "lane_valid": lane_valid,
        "lane_key_valid": lane_valid.any(-1),
        "origin": origin,
        "theta": np.asarray(theta, np.float32),
        "timestamp": np.asarray(s * cfg.step_seconds, np.float32),
    }
    if with_targets:
        type_ok = scenario["x_attr"][idx, 2] != 3
        tv = type_ok[:, None] & hv[:, T - 1:T] & valid[:, T:]  # (N, F)
        out["target"] = np.where(tv[..., None], pos[:, T:] - ctr[:, None], 0).astype(np.float32)
        out["target_valid"] = tv
    return (out, idx.astype(np.int64)) if return_agents else out


def _stack(frames: list[dict], name: str) -> np.ndarray:
    """Stacks per-frame arrays to (G, ...), zero-padding the first axis to the largest frame."""
    arrs = [f[name] for f in frames]
    if arrs[0].ndim == 0:
        return np.stack(arrs)
    n = max(a.shape[0] for a in arrs)
    out = np.zeros((len(arrs), n) + arrs[0].shape[1:], arrs[0].dtype)
    for g, a in enumerate(arrs):
        out[g, :a.shape[0]] = a
    return out


def make_subscenes(scenario: dict, cfg: DataConfig) -> dict:
    """One preprocessed scenario -> one sample: (G, N, ...) arrays and META_FIELDS as str.

    Targets (`target` (G, N, F, 2), `target_valid` (G, N, F)) are present only when the scenario
    observes every future window (not on the test split).
    """
    S = scenario["x_positions"].shape[1]
    with_t = has_targets(scenario, cfg)
    need = cfg.split_points[-1] + (cfg.future_steps if with_t else 0)
    if S < need:
        raise ContractError(f"scenario {scenario.get('scenario_id')}: x_positions has {S} time "
                            f"slots, the sub-scenes need {need}")
    frames = [subscene(scenario, cfg, s, with_t) for s in cfg.split_points]
    sample = {k: _stack(frames, k) for k in frames[0]}
    focal = int(scenario["focal_idx"])
    sample["scenario_id"] = str(scenario["scenario_id"])
    sample["focal_track_id"] = str(scenario["agent_ids"][focal])
    sample["city"] = str(scenario["city"])
    sample["split"] = str(scenario["split"])
    return sample


def load_scenario_npz(path: str | Path) -> dict:
    """Reads one preprocessed scenario (.npz, no pickle) into a dict of arrays."""
    try:
        from .preprocess import load_npz  # the preprocessed .npz reader
    except ImportError:
        load_npz = None
    if load_npz is not None:
        return load_npz(path)
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


class SceneDataset:
    """Preprocessed scenarios -> samples, validated against the contract.

    `root_or_files`: a `pmcore preprocess` folder (`index.json`, pmcore.preprocess), or a list
    of `.npz` paths. `split`: keep only the index entries of this split (train / val / test).

    A folder whose index records the sub-scene settings of `cfg` (`sample_settings`) is read
    from its built samples (`.pms`, pmcore.samplefile: one read per sample, `source` =
    "samples"); with other settings, or from `.npz` paths, each sample is built from its
    scenario (make_subscenes, `source` = "scenarios"). A folder written by an older pmcore
    (index version < preprocess.INDEX_VERSION) is refused: re-run pmcore preprocess.
    """

    def __init__(self, root_or_files, cfg: DataConfig, split: str | None = None):
        self.cfg = getattr(cfg, "data", cfg)
        self._entries: list[dict] = []
        if isinstance(root_or_files, (str, Path)):
            root = Path(root_or_files)
            index = root / "index.json"
            if not index.exists():
                raise FileNotFoundError(f"{root}: no index.json (write it with pmcore.preprocess)")
            try:
                raw = json.loads(index.read_text())
                rows = raw["scenarios"]
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                raise ContractError(f"{index}: not a scenario index ({e})") from None
            from .preprocess import INDEX_VERSION
            from .samplefile import SAMPLE_VERSION, sample_settings

            version = raw.get("version", 1) if isinstance(raw, dict) else None
            if version != INDEX_VERSION or raw.get("sample_version") != SAMPLE_VERSION:
                raise ContractError(
                    f"{index}: preprocessed by another pmcore (index version {version}, sample "
                    f"format {raw.get('sample_version')}; this one reads {INDEX_VERSION} / "
                    f"{SAMPLE_VERSION}): re-run pmcore preprocess --raw RAW --out {root}")
            for key in ("lane_points", "total_steps"):
                if key in raw and raw[key] != getattr(self.cfg, key):
                    raise ContractError(f"{index}: written with {key}={raw[key]}, but "
                                        f"data.{key}={getattr(self.cfg, key)}")
            built = raw.get("sample_settings") == sample_settings(self.cfg)
            for i, r in enumerate(rows):
                for key in ("path",) + (("sample", "N", "M") if built else ()):
                    if key not in r:
                        raise ContractError(f"{index}: scenarios[{i}] has no {key!r}")
                if split is None or r.get("split") == split:
                    e = {**r, "path": str(root / r["path"])}
                    if built:
                        e["sample"] = str(root / r["sample"])
                    self._entries.append(e)
            self.source = "samples" if built else "scenarios"
        else:
            self.source = "scenarios"
            for p in root_or_files:
                self._entries.append({"path": str(p)})
            if split is not None:
                raise ValueError("split= filters an index.json; pass only that split's files")
        self._sizes: dict[int, tuple[int, int]] = {}

    def __len__(self) -> int:
        return len(self._entries)

    def path(self, i: int) -> str:
        return self._entries[i]["path"]

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"SceneDataset index {i} out of range ({len(self)} scenarios)")
        i %= len(self)
        e = self._entries[i]
        path = e.get("sample", e["path"]) if self.source == "samples" else e["path"]
        try:
            if self.source == "samples":  # checked by read_sample and when it was written
                from .samplefile import read_sample
                sample = read_sample(path)
                dims = {"N": e["N"], "M": e["M"]}
            else:
                sample = make_subscenes(load_scenario_npz(path), self.cfg)
                dims = validate_sample(sample, where=path)
        except (ContractError, KeyError) as e:
            msg = str(e)
            raise ContractError(msg if path in msg else f"{path}: {msg}") from e
        self._sizes[i] = (dims["N"], dims["M"])
        return sample

    def sizes(self, exact: bool = False) -> np.ndarray:
        """(len, 2) int array of (N, M) per item, for shape bucketing.

        Read from built samples: the index's exact N and M, no file read. Otherwise
        exact=False uses the index counts (num_actors, num_lanes) where present: upper bounds of
        N and M, no file read; exact=True (or no counts) builds each sample once; cached.
        """
        out = np.zeros((len(self), 2), np.int64)
        for i, e in enumerate(self._entries):
            if self.source == "samples":
                out[i] = (e["N"], e["M"])
            elif i in self._sizes:
                out[i] = self._sizes[i]
            elif not exact and "num_actors" in e and "num_lanes" in e:
                out[i] = (e["num_actors"], e["num_lanes"])
            else:
                self[i]
                out[i] = self._sizes[i]
        return out

