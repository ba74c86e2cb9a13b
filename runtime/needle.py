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

**Bending calibration.**  Linear tets over one ring lock in bending: such a mesh is 1.5-3x too stiff.
Rather than refine the cross-section (which would multiply the knots' cost), the mesh's Young's
modulus is scaled by the ratio of its own end-rotation under a pure end moment to the
Euler-Bernoulli one, M L / (E I), computed once when the model is built (``bending_scale``: 0.564
for the sample bundle's 200 mm, 40-section 18 G needle, i.e. the uncalibrated mesh would bend 0.564
times as far as Euler-Bernoulli).  The tip-force deflection,
which loads the needle differently (linearly varying moment plus shear), is then an independent
check against Euler-Bernoulli (tests: within 5 %).  Axial and torsional stiffness scale too; the
simulation does not use them (the shaft's axial compliance is ~1e-5 of the tissue's).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse.linalg as spla

from brachyprep.runtime import fem
from brachyprep.runtime.errors import ConfigError
from brachyprep.runtime.geometry import signed_volumes
from brachyprep.runtime.tolerances import tol

__all__ = ["GAUGE_DIAMETER_MM", "needle_diameter", "section_mesh", "NeedleModel"]

log = logging.getLogger(__name__)

#: Outer diameter (mm) by Stubs needle gauge (ISO 9626 nominal).
GAUGE_DIAMETER_MM = {
    10: 3.404,
    11: 3.048,
    12: 2.769,
    13: 2.413,
    14: 2.108,
    15: 1.829,
    16: 1.651,
    17: 1.473,
    18: 1.270,
    19: 1.067,
    20: 0.908,
    21: 0.819,
    22: 0.718,
    23: 0.642,
    24: 0.566,
    25: 0.515,
    26: 0.464,
    27: 0.413,
    28: 0.362,
    29: 0.337,
    30: 0.312,
}


def needle_diameter(gauge: int) -> float:
    """Outer diameter (mm) of a needle gauge."""
    try:
        return GAUGE_DIAMETER_MM[int(gauge)]
    except KeyError:
        raise ConfigError(
            f"needle gauge {gauge} is not known; gauges {min(GAUGE_DIAMETER_MM)}-{max(GAUGE_DIAMETER_MM)}",
            hint="set needle.gauge in the scene",
        ) from None


def _polygon_radius(diameter: float, ring: int) -> float:
    """Circumradius of the regular ring-gon whose second moment of area equals the circle's."""
    a = 2 * math.pi / ring
    # I of a regular n-gon with circumradius r about a centroidal axis: n r^4 sin(a) (2 + cos a) / 24
    unit = ring * math.sin(a) * (2 + math.cos(a)) / 24
    return (math.pi * diameter**4 / 64 / unit) ** 0.25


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
        pts[b + 1 : b + per_iface, :2] = ring_xy
        pts[b + 1 : b + per_iface, 2] = z[k]
    for k in range(nl):
        b = n_if + k * per_layer
        zm = 0.5 * (z[k] + z[k + 1])
        pts[b, 2] = zm
        pts[b + 1 : b + per_layer, :2] = face_xy
        pts[b + 1 : b + per_layer, 2] = zm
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
    vol = signed_volumes(pts, T)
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
    _mesh: dict | None = field(default=None, repr=False)

    @property
    def second_moment(self) -> float:
        """Second moment of area of the round shaft, mm^4."""
        return math.pi * self.diameter**4 / 64

    @classmethod
    def build(
        cls,
        *,
        length: float,
        diameter: float,
        youngs_modulus: float,
        poissons_ratio: float,
        sections: int,
        ring: int = 8,
        layer_length: float | None = None,
        calibrate: bool = True,
    ) -> NeedleModel:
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
            I = math.pi * diameter**4 / 64
            rot_eb = length / (youngs_modulus * I)
            scale = rot / rot_eb
            C = C / scale  # modulus x scale  ->  compliance / scale
        knot_z = np.linspace(0.0, length, sections + 1)
        log.debug(
            "needle: %d nodes, %d tets, %d layers/section, bending scale %.3f", len(pts), len(tets), layers, scale
        )
        g, vol = fem.shape_gradients(pts, tets)
        lam, mu = fem.lame(np.array([youngs_modulus * scale]), np.array([poissons_ratio]))
        mesh = {
            "points": pts,
            "tets": tets,
            "grad": g,
            "vol": vol,
            "lam": float(lam[0]),
            "mu": float(mu[0]),
            "lu": lu,
            "scale": scale,
            "interfaces": ifc,
            "fixed": ifc[0],
        }
        return cls(
            length=float(length),
            diameter=float(diameter),
            youngs_modulus=float(youngs_modulus),
            poissons_ratio=float(poissons_ratio),
            sections=int(sections),
            layers=layers,
            ring=ring,
            C=C,
            knot_z=knot_z,
            bending_scale=float(scale),
            nodes=len(pts),
            elements=len(tets),
            _mesh=mesh,
        )

    def deflect(self, knot_forces: np.ndarray) -> np.ndarray:
        """(s + 1, 3) knot displacements (mm, needle frame; row 0 the clamped base = 0) for (s + 1, 3) knot
        forces (N)."""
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

    # ------------------------------------------------------------------ quadratic strain (2.30-2.31)
    def _mesh_data(self) -> dict:
        """The needle's TET4 mesh tables (built by :meth:`NeedleModel.build`)."""
        if self._mesh is None:
            raise ConfigError("this NeedleModel has no mesh: build it with NeedleModel.build(...)")
        return self._mesh

    def nodal_forces(self, knot_forces: np.ndarray) -> np.ndarray:
        """(3 N,) mesh nodal forces of (s + 1, 3) knot forces (each shared equally by its interface)."""
        m = self._mesh_data()
        ifc = m["interfaces"]
        f = np.zeros((len(m["points"]), 3))
        F = np.asarray(knot_forces, float)
        for k in range(1, self.sections + 1):
            f[ifc[k]] += F[k] / ifc.shape[1]
        return f.ravel()

    def knot_displacements(self, u_mesh: np.ndarray) -> np.ndarray:
        """(s + 1, 3) knot displacements (interface means) of a (3 N,) mesh displacement."""
        u = np.asarray(u_mesh, float).reshape(-1, 3)
        return u[self._mesh_data()["interfaces"]].mean(axis=1)

    def _kinematics(self, u_mesh: np.ndarray):
        m = self._mesh_data()
        ue = np.asarray(u_mesh, float).reshape(-1, 3)[m["tets"]]  # (k, 4, 3)
        H = np.einsum("kai,kaj->kij", ue, m["grad"])  # displacement gradient du_i/dX_j
        eye = np.eye(3)
        Fd = eye + H
        # Green-Lagrange strain, as (H + H^T + H^T H) / 2: forming F^T F - I would cancel catastrophically
        # for small displacements (relative noise ~1e-16 / |H|)
        E = 0.5 * (H + np.transpose(H, (0, 2, 1)) + np.einsum("kji,kjl->kil", H, H))
        S = m["lam"] * np.trace(E, axis1=1, axis2=2)[:, None, None] * eye + 2 * m["mu"] * E  # St Venant-Kirchhoff
        return H, Fd, S

    def _assemble_vector(self, fe: np.ndarray) -> np.ndarray:
        m = self._mesh_data()
        f = np.zeros((len(m["points"]), 3))
        np.add.at(f, m["tets"], fe)
        f[m["fixed"]] = 0.0
        return f.ravel()

    def internal_force(self, u_mesh: np.ndarray) -> np.ndarray:
        """(3 N,) internal force of the quadratic-strain (Green-Lagrange, St Venant-Kirchhoff) needle, N."""
        m = self._mesh_data()
        _, Fd, S = self._kinematics(u_mesh)
        P = np.einsum("kij,kjl->kil", Fd, S)  # first Piola-Kirchhoff stress
        return self._assemble_vector(m["vol"][:, None, None] * np.einsum("kij,kaj->kai", P, m["grad"]))

    def quadratic_remainder(self, u_mesh: np.ndarray) -> np.ndarray:
        """f_q(u) of (2.30): the quadratic-strain internal force minus its linear part K_l u, (3 N,) N."""
        m = self._mesh_data()
        H, _, _ = self._kinematics(u_mesh)
        eps = 0.5 * (H + np.transpose(H, (0, 2, 1)))
        Pl = m["lam"] * np.trace(eps, axis1=1, axis2=2)[:, None, None] * np.eye(3) + 2 * m["mu"] * eps
        fl = self._assemble_vector(m["vol"][:, None, None] * np.einsum("kij,kaj->kai", Pl, m["grad"]))
        return self.internal_force(u_mesh) - fl

    def _tangent_lu(self, u_mesh: np.ndarray):
        """LU of the tangent stiffness at u (material + geometric, clamped base)."""
        m = self._mesh_data()
        g, vol, lam, mu, tets = m["grad"], m["vol"], m["lam"], m["mu"], m["tets"]
        _, Fd, S = self._kinematics(u_mesh)
        Fg = np.einsum("kij,kaj->kai", Fd, g)  # (F g_a)_i
        FFt = np.einsum("kij,klj->kil", Fd, Fd)
        gg = np.einsum("kai,kbi->kab", g, g)
        gSg = np.einsum("kai,kij,kbj->kab", g, S, g)
        Ke = (
            lam * np.einsum("kai,kbj->kaibj", Fg, Fg)
            + mu * (np.einsum("kij,kab->kaibj", FFt, gg) + np.einsum("kbi,kaj->kaibj", Fg, Fg))
            + np.einsum("kab,ij->kaibj", gSg, np.eye(3))
        ) * vol[:, None, None, None, None]
        K = fem.assemble(Ke.reshape(len(tets), 12, 12), tets, len(m["points"]))
        return spla.splu(fem.apply_dirichlet(K, m["fixed"]).tocsc())

    def deflect_newton(
        self,
        knot_forces: np.ndarray,
        u0: np.ndarray | None = None,
        *,
        load_steps: int = 1,
        max_iterations: int | None = None,
        tolerance: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray, dict]:
        """Knot displacements under quadratic strain by Newton's method on the tangent stiffness (material +
        geometric), the load applied in ``load_steps`` increments (halved again where one fails).
        u0 : a mesh displacement to start from (e.g. the last step's), with the whole load at once.
        Returns (knots, mesh u, info).  Tested against the elastica (tests/test_needle.py)."""
        max_it = int(max_iterations or tol.needle_newton_iterations)
        eps = float(tolerance or tol.needle_quadratic_tolerance)
        f = self.nodal_forces(knot_forces)
        u = np.zeros_like(f) if u0 is None else np.array(u0, float)
        done, step = (0.0, 1.0 / max(1, load_steps)) if u0 is None else (0.0, 1.0)
        info: dict[str, Any] = {"converged": False, "iterations": 0, "load_steps": 0, "reason": ""}
        while done < 1.0 - 1e-12:
            lam = min(1.0, done + step)
            trial = u.copy()
            ok = False
            for _ in range(max_it):
                r = lam * f - self.internal_force(trial)
                du = self._tangent_lu(trial).solve(r)
                info["iterations"] += 1
                if not np.all(np.isfinite(du)):
                    break
                trial += du
                # converged when the Newton increment is negligible next to the displacement (the residual
                # itself has a rounding floor of ~1e-16 x the axial stiffness, far above small loads)
                if float(np.abs(du).max()) <= eps * max(float(np.abs(trial).max()), 1e-300):
                    ok = True
                    break
            if ok:
                u, done = trial, lam
                info["load_steps"] += 1
            else:
                step *= 0.5
                if step < tol.needle_newton_min_step:
                    info["reason"] = f"Newton failed at load fraction {done:.3g}"
                    log.warning("quadratic needle: %s; using the linear needle", info["reason"])
                    u_lin = self.solve_mesh(f)
                    return self.knot_displacements(u_lin), u_lin, info
        info["converged"] = True
        return self.knot_displacements(u), u, info

    def solve_mesh(self, f: np.ndarray) -> np.ndarray:
        """K_l^-1 f on the whole needle mesh (clamped base; the calibrated modulus), mm."""
        m = self._mesh_data()
        f = np.array(f, float)
        f.reshape(-1, 3)[m["fixed"]] = 0.0
        return m["lu"].solve(f) / m["scale"]

    def deflect_quadratic(
        self,
        knot_forces: np.ndarray,
        u0: np.ndarray | None = None,
        *,
        gain: float = 1.0,
        max_iterations: int | None = None,
        tolerance: float | None = None,
        fallback: str = "newton",
    ) -> tuple[np.ndarray, np.ndarray, dict]:
        """Knot displacements (s + 1, 3) under quadratic strain by the iteration (2.31),
        u_{i+1} = u_i + gain (K_l^-1 [f - f_q(u_i)] - u_i).

        Returns (knot displacements, mesh displacement (3 N,), info).  The iteration is known to diverge
        (the thesis, 2.7): its Jacobian K_l^-1 df_q/du carries the axial stiffness EA against the bending
        stiffness EI / L^2, ~2.5e5 times larger for a brachytherapy needle, so on a slender needle it
        diverges at once whatever the load.  Divergence is detected (no convergence within
        ``max_iterations``, a change growing ``tol.needle_quadratic_growth`` times over, or non-finite
        values), reported in info, and the answer comes from ``fallback``: "newton"
        (:meth:`deflect_newton`, the default) or "linear".  Never NaN.
        """
        max_it = int(max_iterations or tol.needle_quadratic_iterations)
        eps = float(tolerance or tol.needle_quadratic_tolerance)
        f = self.nodal_forces(knot_forces)
        u_lin = self.solve_mesh(f)
        u = u_lin.copy() if u0 is None else np.array(u0, float)
        scale = max(float(np.abs(u_lin).max()), 1e-300)
        first = None
        info: dict[str, Any] = {"converged": False, "iterations": 0, "change": float("nan"), "reason": ""}
        for it in range(1, max_it + 1):
            target = self.solve_mesh(f - self.quadratic_remainder(u))
            step = gain * (target - u)
            u = u + step
            change = float(np.abs(step).max()) / scale
            info.update(iterations=it, change=change)
            if not np.all(np.isfinite(u)):
                info["reason"] = "non-finite"
                break
            first = change if first is None else first
            if change <= eps:
                info["converged"] = True
                return self.knot_displacements(u), u, info
            if change > tol.needle_quadratic_growth * first:
                info["reason"] = f"diverging (change {change:.3g} after {it} iterations)"
                break
        else:
            info["reason"] = f"not converged in {max_it} iterations (change {info['change']:.3g})"
        if fallback == "newton":
            log.info("quadratic needle iteration (2.31) failed (%s); solving by Newton instead", info["reason"])
            knots, u, ninfo = self.deflect_newton(knot_forces, load_steps=tol.needle_newton_load_steps)
            return knots, u, {**info, "fallback": "newton", "newton": ninfo, "converged": ninfo["converged"]}
        log.warning("quadratic needle iteration failed (%s); using the linear needle", info["reason"])
        return self.knot_displacements(u_lin), u_lin, {**info, "fallback": "linear"}
