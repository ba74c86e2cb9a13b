"""The template grid: clinical hole names and their scene positions."""

from __future__ import annotations

import numpy as np
import pytest

from brachyprep.pipeline.engine.build import build
from brachyprep.pipeline.engine.scene import load_scene, scene_from_mapping
from brachyprep.pipeline.geometry.template import place_template
from brachyprep.runtime.errors import ConfigError
from brachyprep.runtime.template import TemplateGrid
from brachyprep.samples.generate import sample_dir

GRID = TemplateGrid(
    columns=tuple("AaBbCcDdEeFfG"),
    rows=tuple(f"{r / 2:g}" for r in range(2, 14)),
    spacing=5.0,
    center_column="D",
    row1_xy=(50.0, 70.0),
)


def test_hole_positions_follow_the_clinical_naming():
    assert GRID.hole_xy("D1").tolist() == [50.0, 70.0]
    assert GRID.hole_xy("D4").tolist() == [50.0, 40.0]  # 3 cm anterior (-y)
    assert GRID.hole_xy("c3.5").tolist() == [45.0, 45.0]
    assert GRID.hole_xy("A1").tolist() == [20.0, 70.0] and GRID.hole_xy("G6.5").tolist() == [80.0, 15.0]
    assert len(GRID.holes()) == 13 * 12


@pytest.mark.parametrize("bad", ["Z1", "D7", "D1.25", "", "4D"])
def test_unknown_holes_name_the_valid_ones(bad):
    with pytest.raises(ConfigError, match=r"template hole .* does not exist; columns A a B b .* rows 1 1\.5"):
        GRID.hole_xy(bad)


def test_placement_on_the_sample_sits_over_the_prostate(tmp_path):
    cs = build(sample_dir(), outdir=tmp_path, until="extract").artifacts["extract"]
    grid = place_template(load_scene(None).get("template"), cs)
    rect = np.concatenate([l.points for p in cs.structure("rectum").planes for l in p.loops])
    assert grid.row1_xy[0] == pytest.approx(57.77, abs=0.01)  # image centre
    assert grid.row1_xy[1] == pytest.approx(rect[:, 1].mean() - 10.0)  # 10 mm anterior of the probe (rectum centroid)
    from shapely.geometry import Point, Polygon

    mid = cs.structure("prostate").planes[5].loops[0].points
    assert Polygon(mid).contains(Point(*grid.hole_xy("D3")))
    explicit = place_template(scene_from_mapping({"template": {"row1_position": [10.0, 20.0]}}).get("template"), cs)
    assert explicit.hole_xy("D1").tolist() == [10.0, 20.0]


def test_planned_holes_bound_the_stored_k_inverse_columns(sample_build, tmp_path):
    """template.holes (a seed plan's needles): K^-1 is stored around those paths only, the bundle offers
    them, and an insertion through one of them is the default bundle's (its footprint's nodes are stored)."""
    from brachyprep.runtime.bundle import open_bundle
    from brachyprep.runtime.simulate import Simulator

    planned = ["E3", "D4"]
    r = build(
        sample_dir(),
        outdir=tmp_path / "planned",
        cache_dir=sample_build.outdir / ".cache",
        scene_overrides={"template": {"holes": planned}},
    )
    assert "kinv" in r.ran and "tile" in r.cached
    k, k0 = r.artifacts["kinv"], sample_build.artifacts["kinv"]
    assert set(k.nodes) < set(k0.nodes) and len(k.nodes) < 0.8 * len(k0.nodes)
    assert r.artifacts["template"].target_holes == ("E3", "D4")  # grid order (row by row)
    with open_bundle(r.outdir / "bundle.vtkhdf") as b, open_bundle(sample_build.outdir / "bundle.vtkhdf") as b0:
        assert list(b.read("/template/holes_over_target")) == ["E3", "D4"]
        assert b.attrs("/template")["planned_holes"] == 1 and b0.attrs("/template")["planned_holes"] == 0
        sim, sim0 = Simulator(b), Simulator(b0)
        steps = list(sim.insert("D4", 30.0, 2.0))
        f = np.array([s.force for s in steps])
        steps0 = list(sim0.insert("D4", 30.0, 2.0))
        f0 = np.array([s.force for s in steps0])
        # the same insertion: a planned hole's corridor is a hole spacing wider than kinv.reach, so the
        # footprint's tail finds stored columns as it does among the full template's corridors
        # (measured: 0.46 % of the footprint lost at most, the default bundle 0.14 %; forces within 2e-5)
        assert max(s.footprint_lost for s in steps) < 0.01 and max(s.footprint_lost for s in steps0) < 0.01
        assert np.abs(f - f0).max() <= 1e-4 * np.abs(f0).max()
        warnings = sim.check_path("D5", 20.0)  # over the target, but not planned
        assert len(warnings) == 1 and "not one of the planned holes" in warnings[0]
    with pytest.raises(ConfigError, match=r"template.holes: 'Z9' not on the template grid"):
        build(sample_dir(), outdir=tmp_path / "bad", until="template", scene_overrides={"template": {"holes": ["Z9"]}})
