"""Stage cull: the thesis's rule (3.1.3), the error-bounded alternative, and their guarantees."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import circle, testdata
from shapely.geometry import Polygon

from brachyprep.pipeline.adapters.dicomio import PatientDir
from brachyprep.pipeline.engine.scene import load_scene, scene_from_mapping
from brachyprep.pipeline.stages.cull import CullConfig, cull, cull_loop, loop_deviation, node_count_table
from brachyprep.pipeline.stages.extract import configure as extract_cfg
from brachyprep.pipeline.stages.extract import extract
from brachyprep.samples.generate import sample_dir


@pytest.fixture(scope="module")
def sample_contours():
    return extract(PatientDir(sample_dir()).load(), extract_cfg(load_scene(sample_dir() / "scene.toml")))


def test_thesis_rule_removes_the_node_that_leaves_the_smaller_gap():
    # Figure 3.1: the closest pair is (P2, P3); d(P1,P2) = 3 < d(P3,P4) = 6, so P2 goes.
    pts = np.array([[0, 0], [10, 0], [13, 0], [13.5, 0], [19.5, 0], [30, 0], [30, 20], [0, 20]], dtype=float)
    keep = cull_loop(pts, CullConfig(threshold=0.6, min_nodes=3))
    assert keep.tolist() == [0, 1, 3, 4, 5, 6, 7]
    # mirrored distances: P3 goes instead
    pts2 = np.array([[0, 0], [7, 0], [13, 0], [13.5, 0], [16.5, 0], [30, 0], [30, 20], [0, 20]], dtype=float)
    assert cull_loop(pts2, CullConfig(threshold=0.6, min_nodes=3)).tolist() == [0, 1, 2, 4, 5, 6, 7]


def test_no_pair_left_closer_than_the_threshold():
    rng = np.random.default_rng(1)
    t = np.sort(rng.uniform(0, 2 * np.pi, 120))
    xy = np.c_[20 * np.cos(t), 14 * np.sin(t)]
    keep = cull_loop(xy, CullConfig(threshold=5.0))
    c = xy[keep]
    gaps = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    assert gaps.min() >= 5.0 and len(keep) >= 5
    assert Polygon(c).is_valid


def test_small_loops_keep_min_nodes():
    keep = cull_loop(circle(0, 0, 1.5, n=12), CullConfig(threshold=5.0, min_nodes=5))
    assert len(keep) == 5
    assert len(cull_loop(circle(0, 0, 1.5, n=12), CullConfig(threshold=5.0, min_nodes=3))) == 3


def _c_shape(gap: float, step: float = 0.7) -> np.ndarray:
    """A C-shaped (concave) loop whose arms are `gap` mm apart: culling must not cross the slit."""
    outer = [(x, 0.0) for x in np.arange(0, 30, step)] + [(30.0, y) for y in np.arange(0, 20, step)]
    outer += [(x, 20.0) for x in np.arange(30, 0, -step)] + [(0.0, y) for y in np.arange(20, 10 + gap / 2, -step)]
    outer += [(x, 10 + gap / 2) for x in np.arange(0, 25, step)] + [(x, 10 - gap / 2) for x in np.arange(25, 0, -step)]
    outer += [(0.0, y) for y in np.arange(10 - gap / 2, 0, -step)]
    xy = np.array(outer)
    keep = np.r_[True, np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-9]
    return xy[keep]


@pytest.mark.parametrize("method", ["thesis", "bounded"])
def test_culling_never_self_intersects_a_narrow_concave_loop(method):
    xy = _c_shape(gap=1.0)
    assert Polygon(xy).is_valid
    keep = cull_loop(xy, CullConfig(method=method, threshold=5.0, max_deviation=0.5))
    assert Polygon(xy[keep]).is_valid and len(keep) < len(xy) / 3


def test_a_removal_whose_chord_would_cross_the_loop_falls_back_to_the_other_node():
    # Closest pair (a, k); the rule prefers removing k, but the chord a-b would cut the
    # channel (v, w) that reaches into triangle a-k-b; so a goes instead.
    xy = np.array(
        [(0, 0), (0.5, 0), (0.5, 4), (-3, 4), (-3, 1), (0.4, 1), (0.4, 0.3), (-3, 0.3), (-3, -6), (0, -6)], float
    )
    assert Polygon(xy).is_valid
    keep = cull_loop(xy, CullConfig(threshold=0.6, min_nodes=3))
    assert keep.tolist() == [1, 2, 3, 4, 5, 6, 7, 8, 9]
    assert Polygon(xy[keep]).is_valid


def test_holes_stay_inside_their_outer_loop():
    outer = circle(0, 0, 10, n=80)
    hole = circle(8.6, 0, 1.0, n=20)[::-1]  # 0.4 mm from the outer boundary
    others = [hole]
    keep = cull_loop(outer, CullConfig(threshold=5.0), others)
    assert Polygon(outer[keep]).contains(Polygon(hole))


def test_bounded_method_respects_its_deviation_bound():
    rng = np.random.default_rng(3)
    t = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    r = 15 + 1.5 * np.sin(5 * t) + rng.normal(0, 0.05, t.size)
    xy = np.c_[r * np.cos(t), r * np.sin(t)]
    thesis = xy[cull_loop(xy, CullConfig(method="thesis", threshold=5.0))]
    bounded = xy[cull_loop(xy, CullConfig(method="bounded", threshold=5.0, max_deviation=0.3))]
    dev_t, dev_b = loop_deviation(xy, thesis), loop_deviation(xy, bounded)
    assert dev_b["hausdorff"] <= 0.3 + 1e-9 < dev_t["hausdorff"]
    assert len(bounded) > len(thesis)


def test_loop_deviation_of_a_known_polygon():
    square = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], dtype=float)
    with_bump = np.array([[0, 0], [5, -1], [10, 0], [10, 10], [0, 10]], dtype=float)
    d = loop_deviation(with_bump, square)
    assert d["hausdorff"] == pytest.approx(1.0)
    assert d["area_change_pct"] == pytest.approx(100 * (100 - 105) / 105)


def test_sample_node_counts_follow_the_thesis_trend(sample_contours):
    table = node_count_table(sample_contours, (3.0, 4.0, 5.0))
    # thesis (262 nodes on 11 contours): 194 / 160 / 142 at 3 / 4 / 5 mm
    assert table["prostate"] == {"original": 282, "3 mm": 193, "4 mm": 152, "5 mm": 116}


def test_cull_stage_reports_deviation_and_keeps_loops_valid(sample_contours):
    res = cull(sample_contours, CullConfig())
    st = res.stats["prostate"]
    assert st["nodes_before"] == 282 and st["nodes_after"] == 116
    assert 0.5 < st["hausdorff_max_mm"] < 4.0 and st["mean_distance_mm"] < 1.0
    assert st["min_loop_nodes"] >= 5
    for s in res.contours.structures:
        for p in s.planes:
            for l in p.loops:
                assert Polygon(l.points).is_valid
    assert res.summary()["structures"]["urethra"]["nodes_after"] == 55


def test_real_eclipse_structures_cull_cleanly():
    scene = scene_from_mapping(
        {
            "structures": {
                "ptv": {"aliases": ["PTV"], "material": "prostate"},
                "bladder": {"aliases": ["Bladder"], "material": "tissue"},
            }
        }
    )
    cs = extract(PatientDir(testdata("eclipse_prostate_phantom")).load(), extract_cfg(scene))
    res = cull(cs, CullConfig(threshold=5.0))
    for name in ("ptv", "bladder"):
        st = res.stats[name]
        assert st["nodes_after"] < st["nodes_before"] / 2
        assert st["hausdorff_max_mm"] < 5.0
    assert all(Polygon(l.points).is_valid for s in res.contours.structures for p in s.planes for l in p.loops)
