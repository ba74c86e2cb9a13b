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
