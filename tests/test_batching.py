"""pmcore.batching: bucket padding, deterministic order, sharding, prefetch and its errors."""

import dataclasses
import threading

import numpy as np
import pytest

from pmcore.batching import (BatchLoader, bucket, bucket_shapes, collate, epoch_order,
                             shard_indices)
from pmcore.config import load_config
from pmcore.contract import BATCH_FIELDS, ContractError, validate_batch, validate_sample

CFG = load_config("tiny").data  # agent_bucket 8, lane_bucket 16
G, T, F, P = CFG.num_frames, CFG.history_steps, CFG.future_steps, CFG.lane_points


def fake_sample(n: int, m: int, seed: int, targets: bool = True) -> dict:
    """A contract-valid sample with N=n, M=m and random contents (real rows nonzero)."""
    rng = np.random.default_rng(seed)
    dims = {"G": G, "N": n, "M": m, "T": T, "F": F, "P": P}
    s = {}
    for k, (letters, dtype) in BATCH_FIELDS.items():
        if not targets and k in ("target", "target_valid"):
            continue
        shape = [int(a) if a.isdigit() else dims[a] for a in letters.split() if a != "B"]
        if dtype == "bool":
            s[k] = np.ones(shape, bool)
        elif dtype == "int32":
            s[k] = rng.integers(1, 4, shape).astype(np.int32)
        else:
            s[k] = (rng.random(shape) + 0.5).astype(np.float32)
    s.update(scenario_id=f"sc{seed}", focal_track_id=str(seed), city="x", split="train")
    validate_sample(s)
    return s


class FakeDataset:
    def __init__(self, sizes, fail_at=None):
        self._sizes = np.asarray(sizes)
        self.fail_at = fail_at
        self.threads = set()

    def __len__(self):
        return len(self._sizes)

    def __getitem__(self, i):
        self.threads.add(threading.get_ident())
        if i == self.fail_at:
            raise ValueError(f"broken scenario {i}")
        n, m = self._sizes[i]
        return fake_sample(int(n), int(m), seed=int(i))

    def sizes(self, exact=False):
        return self._sizes


def test_bucket_rounding():
    assert [bucket(n, 8) for n in (0, 1, 8, 9, 27)] == [8, 8, 8, 16, 32]


def test_collate_pads_to_buckets_and_keeps_contents():
    a, b = fake_sample(3, 10, 0), fake_sample(9, 17, 1)
    batch = collate([a, b], CFG)
    dims = validate_batch(batch)
    assert (dims["G"], dims["B"], dims["N"], dims["M"]) == (G, 2, 16, 32)
    np.testing.assert_array_equal(batch["x_positions"][:, 0, :3], a["x_positions"])
    np.testing.assert_array_equal(batch["x_positions"][:, 1, :9], b["x_positions"])
    assert not batch["x_positions"][:, 0, 3:].any() and not batch["x_valid"][:, 0, 3:].any()
    assert not batch["x_type"][:, 0, 3:].any()
    assert not batch["lane_positions"][:, 1, 17:].any() and not batch["lane_valid"][:, 0, 10:].any()
    np.testing.assert_array_equal(batch["origin"][:, 1], b["origin"])
    assert batch["scenario_id"].tolist() == ["sc0", "sc1"] and batch["scenario_id"].dtype.kind == "U"
    small = collate([a], dataclasses.replace(CFG, agent_bucket=3, lane_bucket=5))
    assert small["x_valid"].shape[2] == 3 and small["lane_valid"].shape[2] == 10


def test_collate_refuses_mixed_target_fields():
    with pytest.raises(ContractError, match="target"):
        collate([fake_sample(2, 4, 0), fake_sample(2, 4, 1, targets=False)], CFG)
    no_t = collate([fake_sample(2, 4, 1, targets=False)], CFG)
    assert "target" not in no_t


def test_epoch_order_is_deterministic_permutation():
    a, b = epoch_order(50, 7, 3, True), epoch_order(50, 7, 3, True)
    np.testing.assert_array_equal(a, b)
    assert sorted(a.tolist()) == list(range(50))
    assert not np.array_equal(a, epoch_order(50, 7, 4, True))
    assert not np.array_equal(a, epoch_order(50, 8, 3, True))
    np.testing.assert_array_equal(epoch_order(5, 7, 3, False), np.arange(5))


def test_shard_indices_wrap_like_distributed_sampler():
    order = np.array([4, 0, 3, 1, 2, 9, 8, 7, 6, 5])
    shards = [shard_indices(order, r, 3) for r in range(3)]
    # padded to 12 by wrapping: [..., 5, 4, 0]; rank r takes positions r, r+3, ...
    assert [s.tolist() for s in shards] == [[4, 1, 8, 5], [0, 2, 7, 4], [3, 9, 6, 0]]
    assert set(np.concatenate(shards).tolist()) == set(order.tolist())
    tiny = [shard_indices(np.array([1, 2]), r, 5).tolist() for r in range(5)]
    assert tiny == [[1], [2], [1], [2], [1]]
    with pytest.raises(ValueError):
        shard_indices(order, 3, 3)


def test_loader_is_deterministic_and_worker_independent():
    sizes = [(1 + i % 13, 5 + 3 * i % 40) for i in range(11)]
    ds = FakeDataset(sizes)
    sync = BatchLoader(ds, CFG, batch_size=4, seed=1, shuffle=True, num_workers=0)
    par = BatchLoader(ds, CFG, batch_size=4, seed=1, shuffle=True, num_workers=2, prefetch=1)
    assert len(sync) == 3 and len(BatchLoader(ds, CFG, batch_size=4, drop_last=True)) == 2
    for e in (0, 1):
        ids_s = [b["scenario_id"].tolist() for b in sync.epoch(e)]
        ids_p = [b["scenario_id"].tolist() for b in par.epoch(e)]
        assert ids_s == ids_p
        want = [f"sc{i}" for i in epoch_order(11, 1, e, True)]
        assert sum(ids_s, []) == want
    assert len(ds.threads) > 1  # the parallel loader built samples off the main thread
    par.set_epoch(1)
    assert [b["scenario_id"].tolist() for b in par] == ids_p
    shapes = {(b["x_valid"].shape[2], b["lane_valid"].shape[2]) for b in sync.epoch(0)}
    assert shapes == sync.bucket_shapes(0)
    assert shapes == bucket_shapes(np.array(sizes), sync.indices(0), CFG)


def test_loader_shards_cover_the_epoch():
    ds = FakeDataset([(2, 3)] * 10)
    ranks = [BatchLoader(ds, CFG, batch_size=2, seed=0, shuffle=True, rank=r, world=3)
             for r in range(3)]
    seen = [sum((b["scenario_id"].tolist() for b in L.epoch(2)), []) for L in ranks]
    assert [len(s) for s in seen] == [4, 4, 4] and all(len(L) == 2 for L in ranks)
    assert {f"sc{i}" for i in range(10)} == set(sum(seen, []))


def test_prefetch_errors_reach_the_consumer():
    ds = FakeDataset([(2, 3)] * 9, fail_at=6)
    loader = BatchLoader(ds, CFG, batch_size=2, num_workers=2, prefetch=2)
    got = []
    with pytest.raises(ValueError, match="broken scenario 6"):
        for b in loader.epoch(0):
            got.append(b["scenario_id"].tolist())
    assert got == [["sc0", "sc1"], ["sc2", "sc3"], ["sc4", "sc5"]]
    # an early break stops the background thread instead of hanging
    it = BatchLoader(FakeDataset([(2, 3)] * 40), CFG, batch_size=2, num_workers=1).epoch(0)
    next(it)
    it.close()
    assert not [t for t in threading.enumerate() if t.name == "BatchLoader"]


def test_real_samples_collate_like_upstream_batch():
    """ANCHORS.md: B=3 [00a0ec58, 0a0a2bb7, 0a1e6f0a] pads to N 25/23/27 per frame, M 71."""
    from test_dataset import SAMPLES, _ingest
    if not SAMPLES.is_dir():
        pytest.skip(f"real AV2 samples not found at {SAMPLES}")
    from pmcore.dataset import make_subscenes
    cfg = load_config("pangumotion").data
    ids = ["00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff", "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca",
           "0a1e6f0a-1817-4a98-b02e-db8c9327d151"]
    batch = collate([make_subscenes(_ingest(i, cfg.total_steps), cfg) for i in ids], cfg)
    dims = validate_batch(batch)
    assert (dims["G"], dims["B"], dims["N"], dims["M"]) == (3, 3, 32, 80)
    # the upstream per-frame padded sizes are the largest real row counts per frame
    assert batch["x_key_valid"].sum(2).max(1).tolist() == [25, 23, 27]
    assert int(np.flatnonzero(batch["lane_key_valid"].any((0, 1))).max()) + 1 == 71
