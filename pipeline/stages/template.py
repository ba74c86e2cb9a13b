"""Place the template grid in the scene, once, for every stage that needs it.

The placement (:func:`brachyprep.pipeline.geometry.template.place_template`) reads the scene's
``template`` section and the *extracted* contours (as the user drew them, before culling): the
probe axis from the rectum, hole <center_column>1 from the image centre.  The holes whose needle
path crosses the target structure (the scene's first structure, the prostate by default) follow
from its outline.  ``mesh`` refines along those paths (``mesh.needle_corridor_size``), ``kinv``
stores the K^-1 columns of the nodes around them, and ``bundle`` offers them to the runtime: one
artifact, so the three cannot disagree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from brachyprep.pipeline.engine.dag import register_stage
from brachyprep.pipeline.engine.scene import Scene
from brachyprep.pipeline.geometry.contours import ContourSet
from brachyprep.pipeline.geometry.template import holes_over, place_template, probe_axis
from brachyprep.runtime.errors import ConfigError
from brachyprep.runtime.template import TemplateGrid

__all__ = ["TemplateConfig", "TemplatePlacement", "template", "configure"]


@dataclass(frozen=True)
class TemplateConfig:
    template: dict  # the scene's template section


def configure(scene: Scene) -> TemplateConfig:
    return TemplateConfig(template=scene.get("template"))


@dataclass(frozen=True)
class TemplatePlacement:
    """The template grid in the scene frame.

    grid : hole names and positions (scene x, y, mm).  probe_xy : (2,) scene x, y of the probe axis, mm.
    target : the structure the needle paths are chosen for.  target_holes : names of the holes the model
    is built for, in grid order: the scene's planned ``template.holes``, else every hole whose path crosses
    the target's outline.
    """

    grid: TemplateGrid
    probe_xy: tuple[float, float]
    target: str
    target_holes: tuple[str, ...]
    planned: bool = False  # target_holes are the scene's template.holes, not every hole over the target
    warnings: tuple[str, ...] = ()

    def target_xy(self) -> dict[str, np.ndarray]:
        """Hole name -> (2,) scene x, y (mm) of the holes over the target."""
        return {n: self.grid.hole_xy(n) for n in self.target_holes}

    def summary(self) -> dict:
        return {
            "row1_xy_mm": [round(v, 3) for v in self.grid.row1_xy],
            "probe_xy_mm": [round(v, 3) for v in self.probe_xy],
            "target": self.target,
            "holes_over_target": len(self.target_holes),
            "planned_holes": self.planned,
        }


@register_stage("template", inputs=("extract",), configure=configure, version="2")
def template(contours: ContourSet, cfg: TemplateConfig) -> TemplatePlacement:
    """The template grid placed in the scene frame, and the holes whose path crosses the target structure."""
    present = [s.name for s in contours.structures if s.planes]
    if not present:
        raise ConfigError(
            "no scene structure has contours: nothing to place the template grid against",
            hint="check the scene's structures and their aliases (brachyprep inspect PATIENT_DIR)",
        )
    target = present[0]
    grid = place_template(cfg.template, contours)
    axis = probe_axis(cfg.template, contours)
    over = holes_over(grid, contours, target)
    planned = [str(h).strip() for h in cfg.template.get("holes") or []]
    warnings = []
    if planned:
        names = grid.holes()
        unknown = [h for h in planned if h not in names]
        if unknown:
            raise ConfigError(
                f"template.holes: {', '.join(repr(h) for h in unknown)} not on the template grid",
                hint=f"holes over the target '{target}': {' '.join(over)}",
            )
        outside = [h for h in planned if h not in over]
        if outside:
            warnings.append(
                f"template.holes: {', '.join(outside)} do not cross the target '{target}' (their paths may miss it)"
            )
        over = {n: names[n] for n in names if n in planned}  # grid order
    return TemplatePlacement(
        grid=grid,
        probe_xy=(float(axis[0]), float(axis[1])),
        target=target,
        target_holes=tuple(over),
        planned=bool(planned),
        warnings=tuple(warnings),
    )
