"""Placing the template grid in the scene from the scene config and the contours.

``template.row1_position`` if given; else hole <center_column>1 sits on the
image's horizontal centre (the structures' centre without images),
``template.row1_height_above_probe`` anterior of the probe axis.  The probe axis
is ``template.probe_axis`` if given, else the centroid of the structure named
``rectum`` (the probe sits in the rectum), else 10 mm below the image's bottom edge.
"""

from __future__ import annotations

import numpy as np

from brachyprep.pipeline.geometry.contours import ContourSet
from brachyprep.runtime.template import TemplateGrid
from brachyprep.runtime.tolerances import tol

__all__ = ["place_template", "probe_axis", "holes_over"]


def probe_axis(tcfg: dict, contours: ContourSet) -> np.ndarray:
    if tcfg.get("probe_axis") is not None:
        return np.asarray(tcfg["probe_axis"], float)
    pts = np.concatenate([l.points for s in contours.structures for p in s.planes for l in p.loops])
    x = pts[:, 0].mean()
    if contours.images is not None:
        lo, hi = contours.images.geometry.bounds()
        x = 0.5 * (lo[0] + hi[0])
    rect = [s for s in contours.structures if s.name == "rectum" and s.planes]
    if rect:
        rp = np.concatenate([l.points for p in rect[0].planes for l in p.loops if not l.hole])
        return np.array([x, rp[:, 1].mean()])
    bottom = contours.images.geometry.bounds()[1, 1] if contours.images is not None else pts[:, 1].max()
    return np.array([x, bottom + tol.probe_below_image])


def place_template(tcfg: dict, contours: ContourSet) -> TemplateGrid:
    """The template grid in the scene frame (``tcfg`` = the scene's ``template`` section)."""
    if tcfg.get("row1_position") is not None:
        row1 = tuple(float(v) for v in tcfg["row1_position"])
    else:
        axis = probe_axis(tcfg, contours)
        row1 = (float(axis[0]), float(axis[1] - tcfg["row1_height_above_probe"]))
    return TemplateGrid(
        columns=tuple(tcfg["columns"]),
        rows=tuple(tcfg["rows"]),
        spacing=float(tcfg["hole_spacing"]),
        center_column=tcfg["center_column"],
        row1_xy=row1,
    )


def holes_over(grid: TemplateGrid, contours: ContourSet, structure: str) -> dict[str, np.ndarray]:
    """The holes of the placed ``grid`` (name -> scene x, y mm) whose needle path crosses ``structure``'s
    outline."""
    from shapely import contains_xy
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    s = contours.structure(structure)
    outline = unary_union([Polygon(l.points) for p in s.planes for l in p.loops if not l.hole])
    return {n: xy for n, xy in grid.holes().items() if contains_xy(outline, xy[0], xy[1])}
