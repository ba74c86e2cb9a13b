"""The brachytherapy template grid: hole names and positions (thesis 1.2; shared by build and runtime).

Holes are named as on the clinical template: a column letter (``A a B b ... G``)
and a row number in cm (``1 1.5 ... 6.5``), e.g. ``D4`` or ``c3.5``.  Adjacent
columns and adjacent rows are ``spacing`` (5 mm) apart.  In the scene frame
(x = image columns, y = image rows, pointing posterior; z = probe/needle axis)
column index increases with +x and row index increases anteriorly (-y).
Needles run along +z (from the perineum, apex to base).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from brachyprep.runtime.errors import ConfigError

__all__ = ["TemplateGrid"]


@dataclass(frozen=True)
class TemplateGrid:
    """columns, rows : hole labels in order; spacing : mm; row1_xy : scene x, y (mm) of hole
    <center_column><rows[0]>."""

    columns: tuple[str, ...]
    rows: tuple[str, ...]
    spacing: float
    center_column: str
    row1_xy: tuple[float, float]

    def hole_xy(self, name: str) -> np.ndarray:
        """(2,) scene x, y (mm) of a named hole, e.g. ``"D4"``."""
        m = re.fullmatch(r"\s*([A-Za-z])\s*([0-9]+(?:\.[05])?)\s*", str(name))
        if not m or m.group(1) not in self.columns or m.group(2) not in self.rows:
            raise ConfigError(
                f"template hole '{name}' does not exist; columns {' '.join(self.columns)}, rows {' '.join(self.rows)}",
                hint="name a hole like D4 or c3.5",
            )
        ci = self.columns.index(m.group(1)) - self.columns.index(self.center_column)
        ri = self.rows.index(m.group(2))
        return np.array([self.row1_xy[0] + ci * self.spacing, self.row1_xy[1] - ri * self.spacing])

    def holes(self) -> dict[str, np.ndarray]:
        """Every hole name -> (2,) scene x, y, mm."""
        return {f"{c}{r}": self.hole_xy(f"{c}{r}") for r in self.rows for c in self.columns}
