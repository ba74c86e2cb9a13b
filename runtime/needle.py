"""The flexible needle: a TET4 mesh of symmetric sections, clamped at the base, condensed to its knots
(thesis 2.7, 3.5, 5.4).

Needle frame: the base (the clamped end, held by the user or the haptic device) at the origin, the
shaft along +z, the tip at z = length (mm).  The shaft is cut into ``sections`` equal sections; the
knots are the centroids of the section interfaces (knot 0 is the clamped base).  A contact node
lying on the shaft between two knots takes its position from them linearly, and the force it puts
on the needle is shared between them linearly (2.32).

**The symmetric section** (the thesis's design goal: a lateral force must not deflect the tip
sideways).  Each section is made of mesh layers; a layer is a prism over a regular ``ring``-gon of
circumradius r.  Interfaces carry a centre node and the ring; a layer adds a mid-height centre node
M and one node at the centre of each lateral quad.  Every tet has M as its apex: 2 per ring edge on
the caps (centre, ring edge) and 4 per lateral quad (one per quad edge, with the quad's centre).
No diagonal is chosen anywhere, so the layer has the full dihedral symmetry of the ring-gon and a
lateral force gives no orthogonal deflection (to rounding; the test checks < 2 %, the thesis's
simple mesh had 2:3).

**Bending calibration.**  Linear tets over one ring lock in bending: such a mesh is 1.5-3x too stiff
(measured: 0.68 of the Euler-Bernoulli deflection at 400 layers over 200 mm, still rising slowly).
Rather than refine the cross-section (which would multiply the knots' cost), the mesh's Young's
modulus is scaled by the ratio of its own end-rotation under a pure end moment to the
Euler-Bernoulli one, M L / (E I), computed once when the model is built.  The tip-force deflection,
which loads the needle differently (linearly varying moment plus shear), is then an independent
check against Euler-Bernoulli (tests: within 5 %).  Axial and torsional stiffness scale too; the
simulation does not use them (the shaft's axial compliance is ~1e-5 of the tissue's).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse.linalg as spla

from brachyprep.runtime import fem
from brachyprep.runtime.errors import ConfigError
from brachyprep.runtime.tolerances import tol

__all__ = ["GAUGE_DIAMETER_MM", "needle_diameter", "section_mesh", "NeedleModel"]

log = logging.getLogger(__name__)

#: Outer diameter (mm) by Stubs needle gauge (ISO 9626 nominal).
GAUGE_DIAMETER_MM = {
    10: 3.404, 11: 3.048, 12: 2.769, 13: 2.413, 14: 2.108, 15: 1.829, 16: 1.651, 17: 1.473,
    18: 1.270, 19: 1.067, 20: 0.908, 21: 0.819, 22: 0.718, 23: 0.642, 24: 0.566, 25: 0.515,
    26: 0.464, 27: 0.413, 28: 0.362, 29: 0.337, 30: 0.312,
}


def needle_diameter(gauge: int) -> float:
    """Outer diameter (mm) of a needle gauge."""
    try:
        return GAUGE_DIAMETER_MM[int(gauge)]
    except KeyError:
        raise ConfigError(f"needle gauge {gauge} is not known; gauges {min(GAUGE_DIAMETER_MM)}-{max(GAUGE_DIAMETER_MM)}",
                          hint="set needle.gauge in the scene") from None


def _polygon_radius(diameter: float, ring: int) -> float:
    """Circumradius of the regular ring-gon whose second moment of area equals the circle's."""
    a = 2 * math.pi / ring
    # I of a regular n-gon with circumradius r about a centroidal axis: n r^4 sin(a) (2 + cos a) / 24
    unit = ring * math.sin(a) * (2 + math.cos(a)) / 24
    return (math.pi * diameter ** 4 / 64 / unit) ** 0.25


def section_mesh(diameter: float, length: float, sections: int, layers: int, ring: int = 8):
    """The symmetric-section TET4 needle mesh in the needle frame (mm).

    Returns points (n, 3), tets (k, 4) right-handed, interfaces (sections + 1, ring + 1) node ids
    of each knot's interface (centre first).
    """
    if sections < 1 or layers < 1 or ring < 3:
        raise ConfigError(f"needle mesh needs sections >= 1, layers >= 1, ring >= 3 (got {sections}, {layers}, {ring})")
    r = _polygon_radius(diameter, ring)
    nl = sections * layers
    z = np.linspace(0.0, length, nl + 1)
    ang = 2 * np.pi * np.arange(ring) / ring
    ring_xy = r * np.stack([np.cos(ang), np.sin(ang)], 1)
    face_xy = r * math.cos(math.pi / ring) * np.stack([np.cos(ang + math.pi / ring), np.sin(ang + math.pi / ring)], 1)
    per_iface, per_layer = ring + 1, ring + 1
    n_if = (nl + 1) * per_iface
    pts = np.zeros((n_if + nl * per_layer, 3))
    for k in range(nl + 1):
        b = k * per_iface
        pts[b, 2] = z[k]
        pts[b + 1:b + per_iface, :2] = ring_xy
        pts[b + 1:b + per_iface, 2] = z[k]
    for k in range(nl):
        b = n_if + k * per_layer
        zm = 0.5 * (z[k] + z[k + 1])
        pts[b, 2] = zm
        pts[b + 1:b + per_layer, :2] = face_xy
        pts[b + 1:b + per_layer, 2] = zm
    j = np.arange(ring)
    j1 = (j + 1) % ring
    tets = []
    for k in range(nl):
        b0, b1, M = k * per_iface, (k + 1) * per_iface, n_if + k * per_layer
        Mv = np.full(ring, M)
        tets.append(np.stack([np.full(ring, b0), b0 + 1 + j, b0 + 1 + j1, Mv], 1))
        tets.append(np.stack([np.full(ring, b1), b1 + 1 + j1, b1 + 1 + j, Mv], 1))
        quad = np.stack([b0 + 1 + j, b0 + 1 + j1, b1 + 1 + j1, b1 + 1 + j], 1)
        F = M + 1 + j
        for e in range(4):
            tets.append(np.stack([quad[:, e], quad[:, (e + 1) % 4], F, Mv], 1))
    T = np.concatenate(tets).astype(np.int64)
    p = pts[T]
    vol = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0])
    T[vol < 0] = T[vol < 0][:, [0, 2, 1, 3]]
    interfaces = (np.arange(0, nl + 1, layers)[:, None] * per_iface + np.arange(per_iface)).astype(np.int64)
    return pts, T, interfaces


@dataclass
class NeedleModel:
    """The needle condensed to its knots: knot displacements = C @ knot forces (needle frame).

    length, diameter : mm; youngs_modulus : MPa; sections : knots beyond the base.
    C : (3 s, 3 s) knot compliance, mm/N, knots 1..s, dofs x, y, z per knot (needle frame).
    knot_z : (s + 1,) mm, knot positions along the shaft, 0 (base) .. length (tip).
    bending_scale : the factor the mesh's modulus was multiplied by (see the module docstring).
    """

    length: float
    diameter: float
    youngs_modulus: float
    poissons_ratio: float
    sections: int
    layers: int
    ring: int
    C: np.ndarray = field(repr=False)
    knot_z: np.ndarray = field(repr=False)
    bending_scale: float = 1.0
    nodes: int = 0
    elements: int = 0

    @property
    def second_moment(self) -> float:
        """Second moment of area of the round shaft, mm^4."""
        return math.pi * self.diameter ** 4 / 64

    @classmethod
    def build(cls, *, length: float, diameter: float, youngs_modulus: float, poissons_ratio: float,
              sections: int, ring: int = 8, layer_length: float | None = None, calibrate: bool = True) -> "NeedleModel":
        """Mesh, assemble, clamp the base interface and condense onto the knots.

        layer_length : target mesh layer length (mm); default ``tol.needle_layer_diameters`` diameters.
        """
        if length <= 0 or diameter <= 0:
            raise ConfigError(f"needle length and diameter must be > 0 mm (got {length}, {diameter})")
        target = layer_length or tol.needle_layer_diameters * diameter
        layers = max(1, math.ceil(length / sections / target))
        pts, tets, ifc = section_mesh(diameter, length, sections, layers, ring)
        E = np.full(len(tets), float(youngs_modulus))
        K = fem.assemble_stiffness(pts, tets, E, np.full(len(tets), float(poissons_ratio)))
        lu = spla.splu(fem.apply_dirichlet(K, ifc[0]).tocsc())
        n3 = 3 * len(pts)
        w = 1.0 / ifc.shape[1]  # a knot's force is shared equally by its interface's nodes
        W = np.zeros((n3, 3 * sections))
        for k in range(1, sections + 1):
            for d in range(3):
                W[3 * ifc[k] + d, 3 * (k - 1) + d] = w
        X = lu.solve(W)
        C = W.T @ X
        C = 0.5 * (C + C.T)
        scale = 1.0
        if calibrate:
            # Pure end moment M about y: axial forces on the tip ring proportional to x.
            tip = ifc[-1]
            x = pts[tip, 0]
            f = np.zeros(n3)
            f[3 * tip + 2] = x / np.sum(x * x)  # unit moment, N mm
            u = lu.solve(f)
            rot = np.sum(u[3 * tip + 2] * x) / np.sum(x * x)  # end rotation, rad (best-fit plane)
            I = math.pi * diameter ** 4 / 64
            rot_eb = length / (youngs_modulus * I)
            scale = rot / rot_eb
            C = C / scale  # modulus x scale  ->  compliance / scale
        knot_z = np.linspace(0.0, length, sections + 1)
        log.debug("needle: %d nodes, %d tets, %d layers/section, bending scale %.3f", len(pts), len(tets), layers, scale)
        return cls(length=float(length), diameter=float(diameter), youngs_modulus=float(youngs_modulus),
                   poissons_ratio=float(poissons_ratio), sections=int(sections), layers=layers, ring=ring,
                   C=C, knot_z=knot_z, bending_scale=float(scale), nodes=len(pts), elements=len(tets))

    def deflect(self, knot_forces: np.ndarray) -> np.ndarray:
        """(s + 1, 3) knot displacements (mm, needle frame; row 0 the clamped base = 0) for (s + 1, 3) knot forces (N)."""
        F = np.asarray(knot_forces, float)
        u = np.zeros((self.sections + 1, 3))
        u[1:] = (self.C @ F[1:].ravel()).reshape(-1, 3)
        return u

    def distribute(self, s: np.ndarray, forces: np.ndarray) -> np.ndarray:
        """(s + 1, 3) knot forces from point forces at arclengths s (mm from the base), shared linearly (2.32)."""
        s = np.clip(np.asarray(s, float), 0.0, self.length)
        F = np.zeros((self.sections + 1, 3))
        h = self.length / self.sections
        i = np.minimum((s // h).astype(int), self.sections - 1)
        t = (s - i * h) / h
        np.add.at(F, i, (1 - t)[:, None] * forces)
        np.add.at(F, i + 1, t[:, None] * forces)
        return F

    def interpolate(self, knots: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (m, 3) and unit tangents (m, 3) at arclengths s on the polyline through ``knots`` (s + 1, 3)."""
        s = np.clip(np.asarray(s, float), 0.0, self.length)
        h = self.length / self.sections
        i = np.minimum((s // h).astype(int), self.sections - 1)
        t = ((s - i * h) / h)[:, None]
        seg = knots[i + 1] - knots[i]
        pos = knots[i] + t * seg
        tang = seg / np.linalg.norm(seg, axis=1, keepdims=True)
        return pos, tang
