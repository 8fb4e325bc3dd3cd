"""The road network of a synthetic AV2 scene: an intersection with 3 or 4 arms, as lane segments.

Local frame, metres, right-hand traffic. Each arm has a reference line (the road's median) that
leaves the intersection mouth at heading phi and may curve gently; outgoing lanes lie to its
right, incoming lanes to its left, lane k = 0 next to the median, an optional bike lane outside.
Arms are cut into segments of 20-40 m at the same reference arc lengths for all lanes, so lanes
side by side are neighbours; intersection connectors (cubic Bezier curves, is_intersection) join
each incoming lane end to outgoing lane starts (straight: same k, left turn: k = 0, right turn:
the outermost lane). `av2_map_json` writes the map in the `log_map_archive_<id>.json` layout.

Shapes: a polyline is (n, 2); `Lane.points` is a dense (n, 2) centreline at about 1 m spacing.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Lane", "RoadMap", "build_map", "av2_map_json", "resample", "heading_of"]


@dataclasses.dataclass
class Lane:
    """A lane segment: dense centreline (n, 2) in travel direction, width, AV2 attributes."""

    id: int
    points: np.ndarray
    width: float
    lane_type: str = "VEHICLE"
    is_intersection: bool = False
    left_mark: str = "NONE"
    right_mark: str = "NONE"
    left_neighbor: int | None = None
    right_neighbor: int | None = None
    predecessors: list[int] = dataclasses.field(default_factory=list)
    successors: list[int] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class RoadMap:
    """Lanes by id, routes (lists of lane ids, start to end) and extra AV2 map elements."""

    lanes: dict[int, Lane]
    routes: list[list[int]]
    bike_routes: list[list[int]]
    sidewalks: list[np.ndarray]             # (n, 2) polylines beside each arm
    drivable_areas: list[np.ndarray]        # (n, 2) polygons
    crossings: list[tuple[np.ndarray, np.ndarray]]  # two (2, 2) edges each


def resample(points: np.ndarray, num: int) -> np.ndarray:
    """A polyline (n, 2) resampled to num points equally spaced by arc length."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(q, s, points[:, 0]), np.interp(q, s, points[:, 1])], axis=1)


def heading_of(points: np.ndarray) -> np.ndarray:
    """Tangent heading (n,) of a polyline (n, 2)."""
    d = np.gradient(points, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def _left_normal(points: np.ndarray) -> np.ndarray:
    h = heading_of(points)
    return np.stack([-np.sin(h), np.cos(h)], axis=1)


def _bezier(p0, h0, p1, h1, num=24) -> np.ndarray:
    c = 0.4 * np.linalg.norm(p1 - p0)
    a, b = p0 + c * np.array([np.cos(h0), np.sin(h0)]), p1 - c * np.array([np.cos(h1), np.sin(h1)])
    u = np.linspace(0.0, 1.0, num)[:, None]
    return (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * a + 3 * (1 - u) * u ** 2 * b + u ** 3 * p1


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


@dataclasses.dataclass
class _Arm:
    phi: float
    ref: np.ndarray        # (n, 2) median from the mouth outward, 1 m spacing
    n_in: int
    n_out: int
    width: float
    bike: bool
    cuts: list[int]        # indices into ref where segments end
    out_lanes: list[list[int]] = dataclasses.field(default_factory=list)  # per k: segment ids
    in_lanes: list[list[int]] = dataclasses.field(default_factory=list)
    bike_out: list[int] = dataclasses.field(default_factory=list)
    bike_in: list[int] = dataclasses.field(default_factory=list)

    def half_width(self, side: int) -> float:
        n = self.n_out if side < 0 else self.n_in
        return n * self.width + (1.5 if self.bike else 0.0)


def _arms(rng: np.random.Generator) -> list[_Arm]:
    num = 3 if rng.random() < 0.3 else 4
    base = rng.uniform(-np.pi, np.pi)
    skip = int(rng.integers(4))
    phis = [base + k * np.pi / 2 + rng.uniform(-0.25, 0.25)
            for k in range(4) if num == 4 or k != skip]
    width = rng.uniform(3.2, 4.0)
    arms = []
    for phi in phis:
        n_in, n_out = (int(rng.integers(1, 3)),) * 2
        length = rng.uniform(80.0, 130.0)
        kappa = rng.uniform(-1 / 250, 1 / 250) if rng.random() < 0.5 else 0.0
        s = np.arange(0.0, length + 1e-9, 1.0)
        h = phi + kappa * s
        d = np.stack([np.cos(h), np.sin(h)], axis=1)
        cum = np.concatenate([[np.zeros(2)], np.cumsum(d[:-1], axis=0)])
        cuts, at = [], 0
        while at < len(s) - 1:
            at = min(len(s) - 1, at + int(rng.integers(20, 41)))
            if len(s) - 1 - at < 10:
                at = len(s) - 1
            cuts.append(at)
        arms.append(_Arm(phi, cum, n_in, n_out, width, bool(rng.random() < 0.4), cuts))
    mouth = max(max(a.half_width(-1), a.half_width(1)) for a in arms) + 4.0
    for a in arms:
        a.ref = a.ref + mouth * np.array([np.cos(a.phi), np.sin(a.phi)])
    return arms


class _Ids:
    def __init__(self, rng):
        self.next = int(rng.integers(10_000_000, 400_000_000))

    def __call__(self) -> int:
        self.next += 1 + int(self.next % 7 == 0)
        return self.next


def _arm_lanes(arm: _Arm, lanes: dict[int, Lane], new_id: _Ids) -> None:
    n = _left_normal(arm.ref)
    specs = [(-1, k, -(k + 0.5) * arm.width, arm.width, "VEHICLE") for k in range(arm.n_out)]
    specs += [(1, k, (k + 0.5) * arm.width, arm.width, "VEHICLE") for k in range(arm.n_in)]
    if arm.bike:
        specs += [(-1, -1, -(arm.n_out * arm.width + 0.75), 1.5, "BIKE"),
                  (1, -1, arm.n_in * arm.width + 0.75, 1.5, "BIKE")]
    starts = [0] + arm.cuts[:-1]
    by_key = {}
    for side, k, off, w, kind in specs:
        line = arm.ref + off * n
        ids = []
        for a, b in zip(starts, arm.cuts):
            pts = line[a: b + 1]
            if side > 0:
                pts = pts[::-1]
            ids.append(new_id())
            outer = kind == "BIKE" or k == (arm.n_out if side < 0 else arm.n_in) - 1
            lanes[ids[-1]] = Lane(
                ids[-1], pts, w, kind,
                left_mark="DOUBLE_SOLID_YELLOW" if (k == 0 and kind == "VEHICLE") else
                ("SOLID_WHITE" if kind == "BIKE" else "DASHED_WHITE"),
                right_mark="SOLID_WHITE" if outer else "DASHED_WHITE")
        if side > 0:
            ids = ids[::-1]  # travel order: far end -> mouth
        for p, q in zip(ids[:-1], ids[1:]):
            lanes[p].successors.append(q)
            lanes[q].predecessors.append(p)
        by_key[(side, k)] = ids
    arm.out_lanes = [by_key[(-1, k)] for k in range(arm.n_out)]
    arm.in_lanes = [by_key[(1, k)] for k in range(arm.n_in)]
    arm.bike_out, arm.bike_in = by_key.get((-1, -1), []), by_key.get((1, -1), [])
    for group in (arm.out_lanes, arm.in_lanes):
        for k in range(len(group) - 1):  # k + 1 is further from the median: the right neighbour
            for inner, outer in zip(group[k], group[k + 1]):
                lanes[inner].right_neighbor, lanes[outer].left_neighbor = outer, inner


def _connect(a_ids: list[int], b_ids: list[int], lanes, new_id, width, kind) -> int:
    src, dst = lanes[a_ids[-1]], lanes[b_ids[0]]
    p0, p1 = src.points[-1], dst.points[0]
    h0, h1 = heading_of(src.points)[-1], heading_of(dst.points)[0]
    pts = _bezier(p0, h0, p1, h1)
    length = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    pts = resample(pts, max(3, int(length) + 1))
    cid = new_id()
    lanes[cid] = Lane(cid, pts, width, kind, is_intersection=True,
                      predecessors=[src.id], successors=[dst.id])
    src.successors.append(cid)
    dst.predecessors.append(cid)
    return cid


def build_map(rng: np.random.Generator) -> RoadMap:
    """A random intersection map (see module doc)."""
    arms = _arms(rng)
    lanes: dict[int, Lane] = {}
    new_id = _Ids(rng)
    for arm in arms:
        _arm_lanes(arm, lanes, new_id)
    routes, bike_routes = [], []
    for a in arms:
        for b in arms:
            if a is b:
                continue
            turn = _wrap(b.phi - (a.phi + np.pi))
            if abs(turn) < np.pi / 4:
                pairs = [(k, k) for k in range(min(a.n_in, b.n_out))]
            elif turn > 0:
                pairs = [(0, 0)]
            else:
                pairs = [(a.n_in - 1, b.n_out - 1)]
            for i, j in pairs:
                c = _connect(a.in_lanes[i], b.out_lanes[j], lanes, new_id, a.width, "VEHICLE")
                routes.append(a.in_lanes[i] + [c] + b.out_lanes[j])
            if a.bike and b.bike and turn < np.pi / 4:
                c = _connect(a.bike_in, b.bike_out, lanes, new_id, 1.5, "BIKE")
                bike_routes.append(a.bike_in + [c] + b.bike_out)
    sidewalks, areas, crossings = [], [], []
    for arm in arms:
        n = _left_normal(arm.ref)
        lo, hi = -arm.half_width(-1), arm.half_width(1)
        sidewalks += [arm.ref + (lo - 2.0) * n, arm.ref + (hi + 2.0) * n]
        areas.append(np.concatenate([arm.ref + lo * n, (arm.ref + hi * n)[::-1]]))
        m0, m1 = arm.ref[0] + lo * n[0], arm.ref[0] + hi * n[0]
        t = arm.ref[3] - arm.ref[0]
        crossings.append((np.stack([m0, m1]), np.stack([m0 + t, m1 + t])))
    mouths = [arm.ref[0] + s * arm.half_width(s) * _left_normal(arm.ref)[0]
              for arm in arms for s in (-1, 1)]
    centre = np.mean(mouths, axis=0)
    order = np.argsort([np.arctan2(*(m - centre)[::-1]) for m in mouths])
    areas.append(np.array(mouths)[order])
    return RoadMap(lanes, routes, bike_routes, sidewalks, areas, crossings)


def _pts(xy: np.ndarray, z: float) -> list[dict]:
    z = round(float(z), 2)
    return [{"x": x, "y": y, "z": z} for x, y in np.round(xy, 2).tolist()]


def av2_map_json(road: RoadMap, transform, z: float) -> dict:
    """The map in the AV2 `log_map_archive_<id>.json` structure; transform maps (n, 2) local
    points to global ones."""
    segs = {}
    for lane in road.lanes.values():
        length = np.linalg.norm(np.diff(lane.points, axis=0), axis=1).sum()
        centre = resample(lane.points, int(np.clip(round(length / 3.0) + 1, 2, 21)))
        n = _left_normal(centre)
        half = lane.width / 2.0
        segs[str(lane.id)] = {
            "centerline": _pts(transform(centre), z),
            "id": lane.id,
            "is_intersection": lane.is_intersection,
            "lane_type": lane.lane_type,
            "left_lane_boundary": _pts(transform(centre + half * n), z),
            "left_lane_mark_type": lane.left_mark,
            "left_neighbor_id": lane.left_neighbor,
            "predecessors": list(lane.predecessors),
            "right_lane_boundary": _pts(transform(centre - half * n), z),
            "right_lane_mark_type": lane.right_mark,
            "right_neighbor_id": lane.right_neighbor,
            "successors": list(lane.successors),
        }
    base = max(road.lanes) + 1000
    areas = {str(base + i): {"area_boundary": _pts(transform(poly), z), "id": base + i}
             for i, poly in enumerate(road.drivable_areas)}
    base += len(areas) + 1000
    crossings = {str(base + i): {"edge1": _pts(transform(e1), z), "edge2": _pts(transform(e2), z),
                                 "id": base + i} for i, (e1, e2) in enumerate(road.crossings)}
    return {"drivable_areas": areas, "lane_segments": segs, "pedestrian_crossings": crossings}
