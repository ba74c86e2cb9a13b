"""Stage ``cull``: remove superfluous contour nodes (thesis 3.1.3).

Two methods (scene ``cull.method``):

* ``thesis`` - on each loop, repeatedly take the closest pair of consecutive
  nodes (P_i, P_i+1) closer than ``threshold``; remove P_i if |P_i-1 P_i| <
  |P_i+1 P_i+2|, else P_i+1 (the one whose removal leaves the smaller gap);
  until no pair is closer than the threshold.
* ``bounded`` - the same order, but a removal is refused when the new edge
  would pass farther than ``max_deviation`` from any original point it replaces;
  then the other node of the pair is tried, and if neither can go the pair stays.

Both never go below ``min_nodes`` per loop and refuse a removal whose new edge
would cross an edge of any loop on the plane (no self-intersections, holes stay
inside).  A structure may set its own method, threshold and max_deviation
(``structures.NAME.cull``, merged onto the ``cull`` section).  Written by hand because no library in the
stack implements this
specific rule (shapely's simplify is Douglas-Peucker, an error bound with no
spacing criterion); a heap of edge lengths with lazy invalidation makes it
O(n log n) per loop plus the O(n) crossing test per removal.
"""

from __future__ import annotations

import heapq
import logging
from dataclasses import dataclass, replace

import numpy as np

from brachyprep.pipeline.engine.dag import register_stage
from brachyprep.pipeline.engine.scene import Scene
from brachyprep.pipeline.geometry.contours import ContourSet, Loop, Plane, Structure, signed_area
from brachyprep.runtime.tolerances import tol

__all__ = ["CullConfig", "cull", "cull_loop", "loop_deviation", "CullResult", "node_count_table", "configure"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CullConfig:
    method: str = "thesis"
    threshold: float = 5.0  # mm
    max_deviation: float = 0.5  # mm, method "bounded"
    min_nodes: int = 5
    per_structure: tuple[tuple[str, tuple[tuple[str, object], ...]], ...] = ()  # structure -> its own keys

    def for_structure(self, name: str) -> CullConfig:
        """This configuration with a structure's own ``cull`` keys (structures.NAME.cull) applied."""
        own = dict(self.per_structure).get(name)
        return self if not own else replace(self, **dict(own), per_structure=())


def configure(scene: Scene) -> CullConfig:
    c = scene.get("cull")
    own = tuple((n, tuple(sorted(s["cull"].items()))) for n, s in scene.get("structures").items() if s.get("cull"))
    return CullConfig(
        method=c["method"],
        threshold=float(c["threshold"]),
        max_deviation=float(c["max_deviation"]),
        min_nodes=int(c["min_nodes"]),
        per_structure=own,
    )


def _segments_cross(a: np.ndarray, b: np.ndarray, segs: np.ndarray) -> bool:
    """Does segment a-b properly cross (or touch) any of segs (k, 2, 2)?"""
    if len(segs) == 0:
        return False
    p, q = segs[:, 0], segs[:, 1]

    def orient(u, v, w):
        return (v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1]) - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0])

    d1 = orient(a, b, p)
    d2 = orient(a, b, q)
    d3 = orient(p, q, a)
    d4 = orient(p, q, b)
    eps = tol.duplicate_point**2
    return bool(np.any((d1 * d2 < -eps) & (d3 * d4 < -eps)))


def _point_segment_distance(pts: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    denom = float(ab @ ab)
    t = np.zeros(len(pts)) if denom == 0 else np.clip((pts - a) @ ab / denom, 0.0, 1.0)
    return np.linalg.norm(pts - (a + t[:, None] * ab), axis=1)


def cull_loop(xy: np.ndarray, cfg: CullConfig, others: list[np.ndarray] | None = None) -> np.ndarray:
    """Indices (ascending) of the nodes of loop ``xy`` (m, 2) mm that survive culling.

    ``others``: the other loops on the same plane (their edges must not be crossed).
    """
    m = len(xy)
    floor = max(cfg.min_nodes, tol.min_loop_nodes)
    if m <= floor:
        return np.arange(m)
    nxt = np.roll(np.arange(m), -1)
    prv = np.roll(np.arange(m), 1)
    alive = np.ones(m, dtype=bool)
    count = m
    other_segs = [np.stack([o, np.roll(o, -1, axis=0)], axis=1) for o in (others or []) if len(o) >= 2]
    other_segs = np.concatenate(other_segs) if other_segs else np.zeros((0, 2, 2))

    def dist(i: int) -> float:
        return float(np.linalg.norm(xy[nxt[i]] - xy[i]))

    heap = [(dist(i), i, int(nxt[i])) for i in range(m)]
    heapq.heapify(heap)
    frozen: set[tuple[int, int]] = set()

    def removable(k: int) -> bool:
        a, b = int(prv[k]), int(nxt[k])
        # Crossing test against every current edge not touching the new edge a-b.
        idx = np.nonzero(alive)[0]
        j = nxt[idx]
        mask = (idx != a) & (idx != k) & (j != b) & (idx != b) & (j != a)
        segs = np.stack([xy[idx[mask]], xy[j[mask]]], axis=1)
        if _segments_cross(xy[a], xy[b], segs) or _segments_cross(xy[a], xy[b], other_segs):
            return False
        if cfg.method == "bounded":
            span = np.arange(a + 1, a + 1 + ((b - a - 1) % m)) % m  # original points between a and b
            if len(span) and _point_segment_distance(xy[span], xy[a], xy[b]).max() > cfg.max_deviation:
                return False
        return True

    while heap and count > floor:
        d, i, j = heapq.heappop(heap)
        if d >= cfg.threshold:
            break
        if not (alive[i] and alive[j] and nxt[i] == j) or (i, j) in frozen:
            continue
        d_prev = float(np.linalg.norm(xy[i] - xy[prv[i]]))
        d_next = float(np.linalg.norm(xy[nxt[j]] - xy[j]))
        order = (i, j) if d_prev < d_next else (j, i)
        for k in order:
            if removable(k):
                a, b = int(prv[k]), int(nxt[k])
                alive[k] = False
                nxt[a], prv[b] = b, a
                count -= 1
                heapq.heappush(heap, (float(np.linalg.norm(xy[b] - xy[a])), a, b))
                break
        else:
            frozen.add((i, j))
    return np.nonzero(alive)[0]


def loop_deviation(original: np.ndarray, culled: np.ndarray, step: float = 0.1) -> dict:
    """Symmetric Hausdorff (max) and mean distance between two closed polygons, mm; area change, %."""
    from shapely import LinearRing, distance, points, segmentize

    ro, rc = LinearRing(original), LinearRing(culled)
    so = np.asarray(segmentize(ro, step).coords)
    sc = np.asarray(segmentize(rc, step).coords)
    d_oc = distance(points(so), rc)
    d_co = distance(points(sc), ro)
    a0 = abs(signed_area(original))
    a1 = abs(signed_area(culled))
    return {
        "hausdorff": float(max(d_oc.max(), d_co.max())),
        "mean": float(np.concatenate([d_oc, d_co]).mean()),
        "area_change_pct": float(100.0 * (a1 - a0) / a0) if a0 > 0 else 0.0,
    }


@dataclass(frozen=True)
class CullResult:
    """``cull`` output: the culled contours plus their deviation from the originals."""

    contours: ContourSet
    original: ContourSet
    config: CullConfig
    stats: dict  # structure name -> {nodes_before, nodes_after, hausdorff_max, mean, area_change_pct_max}
    warnings: tuple[str, ...] = ()

    def summary(self) -> dict:
        return {"method": self.config.method, "threshold_mm": self.config.threshold, "structures": self.stats}


def _cull_structure(s: Structure, cfg: CullConfig) -> tuple[Structure, dict]:
    planes = []
    devs = []
    for p in s.planes:
        loops = []
        current = [l.points for l in p.loops]
        for li, loop in enumerate(p.loops):
            others = [c for k, c in enumerate(current) if k != li]
            keep = cull_loop(loop.points, cfg, others)
            new = np.ascontiguousarray(loop.points[keep])
            current[li] = new
            loops.append(Loop(points=new, hole=loop.hole, origin=loop.origin))
            devs.append(loop_deviation(loop.points, new))
        planes.append(Plane(z=p.z, loops=tuple(loops)))
    out = Structure(name=s.name, roi_name=s.roi_name, roi_number=s.roi_number, planes=tuple(planes), markers=s.markers)
    stats = {
        "nodes_before": s.n_points,
        "nodes_after": out.n_points,
        "hausdorff_max_mm": max((d["hausdorff"] for d in devs), default=0.0),
        "mean_distance_mm": float(np.mean([d["mean"] for d in devs])) if devs else 0.0,
        "area_change_pct_max": max((abs(d["area_change_pct"]) for d in devs), default=0.0),
        "min_loop_nodes": min((len(l.points) for pl in out.planes for l in pl.loops), default=0),
    }
    return out, stats


@register_stage("cull", inputs=("extract",), configure=configure, version="1")
def cull(contours: ContourSet, cfg: CullConfig) -> CullResult:
    """Cull contour nodes closer than the threshold (thesis 3.1.3), reporting the deviation."""
    structures, stats = [], {}
    for s in contours.structures:
        own = cfg.for_structure(s.name)
        new, st = _cull_structure(s, own)
        st["method"], st["threshold_mm"] = own.method, own.threshold
        structures.append(new)
        stats[s.name] = st
        log.info(
            "cull %s: %d -> %d nodes, Hausdorff %.2f mm",
            s.name,
            st["nodes_before"],
            st["nodes_after"],
            st["hausdorff_max_mm"],
        )
    culled = replace(contours, structures=tuple(structures), warnings=(), notices=())
    return CullResult(contours=culled, original=contours, config=cfg, stats=stats)


def node_count_table(
    contours: ContourSet, thresholds=(3.0, 4.0, 5.0), method: str = "thesis", min_nodes: int = 5
) -> dict:
    """Thesis-style table: structure -> {"original": n, threshold: n_after, ...}."""
    table: dict[str, dict] = {}
    for s in contours.structures:
        row = {"original": s.n_points}
        for t in thresholds:
            row[f"{t:g} mm"] = _cull_structure(s, CullConfig(method=method, threshold=t, min_nodes=min_nodes))[
                0
            ].n_points
        table[s.name] = row
    return table
