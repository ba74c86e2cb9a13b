"""The flexible needle model (thesis 2.7, 3.5): TET4 symmetric sections, clamped base, knot compliance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from brachyprep.runtime.errors import ConfigError
from brachyprep.runtime.needle import NeedleModel, needle_diameter, section_mesh

E_STEEL = 200000.0  # MPa


@pytest.fixture(scope="module")
def needle():
    return NeedleModel.build(
        length=200.0, diameter=needle_diameter(18), youngs_modulus=E_STEEL, poissons_ratio=0.3, sections=40
    )


def _eb_tip(force, length, E, I):
    return force * length**3 / (3 * E * I)


def test_gauge_table_and_errors():
    assert needle_diameter(18) == 1.27 and needle_diameter(20) == 0.908
    with pytest.raises(ConfigError, match="gauge 9"):
        needle_diameter(9)


def test_symmetric_sections_are_right_handed_and_conforming():
    pts, tets, ifc = section_mesh(1.27, 20.0, sections=4, layers=3, ring=8)
    p = pts[tets]
    vol = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6
    assert (vol > 0).all()
    assert ifc.shape == (5, 9) and np.allclose(pts[ifc[:, 0], 2], [0, 5, 10, 15, 20])
    # conforming: every interior face is shared by exactly two tets, boundary faces lie on the hull
    faces = np.sort(
        np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 2, 3]], tets[:, [0, 1, 3]], tets[:, [0, 1, 2]]]), axis=1
    )
    _, counts = np.unique(faces, axis=0, return_counts=True)
    assert counts.max() == 2
    assert math.isclose(vol.sum(), 20.0 * 8 / 2 * (pts[ifc[0, 1], 0] ** 2) * math.sin(2 * math.pi / 8), rel_tol=1e-12)


@pytest.mark.parametrize("axis", [0, 1])
def test_cantilever_tip_force_matches_euler_bernoulli_within_5_percent(needle, axis):
    F = np.zeros((needle.sections + 1, 3))
    F[-1, axis] = 0.1  # N at the tip
    u = needle.deflect(F)
    eb = _eb_tip(0.1, needle.length, E_STEEL, needle.second_moment)
    assert abs(u[-1, axis] / eb - 1) < 0.05, (u[-1, axis], eb)
    assert abs(u[-1, axis] / eb - 1) < 0.01  # measured 0.05 %
    # and the whole deflection line follows EB: w(z) = F z^2 (3L - z) / (6 E I)
    z = needle.knot_z
    line = 0.1 * z**2 * (3 * needle.length - z) / (6 * E_STEEL * needle.second_moment)
    assert np.max(np.abs(u[:, axis] - line)) < 0.02 * eb


def test_load_cases_other_than_the_calibration_match_euler_bernoulli():
    """The bending calibration uses an end moment; a mid-span force and a shorter needle are independent checks."""
    nd = NeedleModel.build(
        length=120.0, diameter=needle_diameter(17), youngs_modulus=E_STEEL, poissons_ratio=0.3, sections=24
    )
    I = nd.second_moment
    a = nd.knot_z[12]
    F = np.zeros((nd.sections + 1, 3))
    F[12, 1] = 0.2
    u = nd.deflect(F)
    eb = 0.2 * a**2 * (3 * nd.length - a) / (6 * E_STEEL * I)
    assert abs(u[-1, 1] / eb - 1) < 0.05
    assert 0.4 < nd.bending_scale < 0.8  # TET4 over one ring locks: the mesh alone is 1.3-2.5x too stiff


def test_lateral_force_rotating_around_the_tip_deflects_along_it(needle):
    """The symmetric section design: orthogonal deflection < 2 % (the thesis's simple mesh: 2:3), isotropic
    magnitude."""
    mags, ortho = [], []
    for ang in np.radians(np.arange(0, 360, 15)):
        d = np.array([math.cos(ang), math.sin(ang), 0.0])
        F = np.zeros((needle.sections + 1, 3))
        F[-1] = 0.05 * d
        u = needle.deflect(F)[-1]
        along = u @ d
        mags.append(along)
        ortho.append(np.linalg.norm(u[:2] - along * d[:2]) / along)
    assert max(ortho) < 0.02
    assert max(ortho) < 1e-6  # measured ~3e-8: the design has the ring's full dihedral symmetry
    assert np.ptp(mags) / np.mean(mags) < 1e-6


def test_knot_compliance_is_symmetric_positive_definite_and_zero_load_is_zero(needle):
    C = needle.C
    assert np.abs(C - C.T).max() <= 1e-12 * np.abs(C).max()
    assert np.linalg.eigvalsh(C).min() > 0
    assert not np.any(needle.deflect(np.zeros((needle.sections + 1, 3))))


def test_force_projection_onto_knots_preserves_force_and_moment(needle):
    """(2.32): a contact force between two knots is shared linearly; the sum and the moment about the base are kept."""
    s = np.array([12.5, 101.0, 199.0])
    f = np.array([[0.1, -0.2, 0.05], [0.0, 0.3, -0.1], [-0.2, 0.1, 0.4]])
    K = needle.distribute(s, f)
    assert np.allclose(K.sum(axis=0), f.sum(axis=0), atol=1e-15)
    z = needle.knot_z
    # moment of the lateral forces about the base (lever arm along z)
    assert np.allclose((K[:, :2] * z[:, None]).sum(axis=0), (f[:, :2] * s[:, None]).sum(axis=0), atol=1e-12)
    knots = np.zeros((needle.sections + 1, 3))
    knots[:, 2] = z
    pos, tang = needle.interpolate(knots, s)
    assert np.allclose(pos[:, 2], s) and np.allclose(tang, [0, 0, 1])


def _elastica(alpha):
    """Cantilever under a fixed-direction tip force, exact (inextensible elastica): tip deflection / L and
    axial shortening / L for alpha = F L^2 / (E I).  Solved here with scipy's BVP solver."""
    from scipy.integrate import solve_bvp

    def f(s, y):
        return np.vstack([y[1], -alpha * np.cos(y[0]), np.sin(y[0]), np.cos(y[0])])

    def bc(a, b):
        return np.array([a[0], b[1], a[2], a[3]])

    s = np.linspace(0, 1, 200)
    y0 = np.zeros((4, s.size))
    y0[3] = s
    sol = solve_bvp(f, bc, s, y0, tol=1e-10)
    assert sol.success
    end = sol.sol(1.0)
    return float(end[2]), float(1 - end[3])


@pytest.fixture(scope="module")
def long_needle():
    return NeedleModel.build(
        length=160.0, diameter=needle_diameter(18), youngs_modulus=E_STEEL, poissons_ratio=0.3, sections=32
    )


@pytest.mark.parametrize("alpha", [1.0, 3.0])
def test_quadratic_needle_matches_the_elastica_at_large_deflection(long_needle, alpha):
    """Quadratic strain (2.30): a 0.6-3 N tip force bends a 160 mm 18 G needle by 30-60 % of its length
    (the thesis's Fig. 3.7: > 6 cm at 0.6 N).  Newton on the needle mesh against the exact elastica."""
    nd = long_needle
    EI = E_STEEL * nd.second_moment
    F = np.zeros((nd.sections + 1, 3))
    F[-1, 0] = alpha * EI / nd.length**2
    knots, u, info = nd.deflect_newton(F, load_steps=2)
    assert info["converged"]
    dv, dh = _elastica(alpha)
    assert abs(knots[-1, 0] / nd.length - dv) < 0.01 * dv  # measured 0.03-0.05 %
    assert abs(-knots[-1, 2] / nd.length - dh) < 0.02 * dh  # the shortening too
    lin = nd.deflect(F)[-1, 0] / nd.length
    assert lin > dv * 1.05  # the linear needle overshoots: the nonlinearity matters here


def test_the_fixed_point_iteration_2_31_diverges_on_a_slender_needle_and_says_so(long_needle):
    nd = long_needle
    F = np.zeros((nd.sections + 1, 3))
    F[-1, 1] = 0.1 * E_STEEL * nd.second_moment / nd.length**2
    knots, u, info = nd.deflect_quadratic(F, fallback="linear")
    assert not info["converged"] and "diverging" in info["reason"] and info["fallback"] == "linear"
    assert np.all(np.isfinite(knots)) and np.allclose(knots, nd.deflect(F), rtol=1e-9, atol=1e-6)  # mm; 5 mm deflection
    knots, u, info = nd.deflect_quadratic(F)  # default: Newton takes over
    assert info["converged"] and info["fallback"] == "newton"
    assert abs(knots[-1, 1] / nd.length - _elastica(0.1)[0]) < 1e-3
    # a load small enough for the iteration's Jacobian to contract: it converges by itself
    F[-1, 1] = 1e-9
    knots, u, info = nd.deflect_quadratic(F)
    assert info["converged"] and "fallback" not in info
    lin = nd.deflect(F)
    assert np.abs(knots - lin).max() < 1e-6 * np.abs(lin).max()


@pytest.mark.parametrize("E, nu", [(50000.0, 0.2), (50000.0, 0.45), (250000.0, 0.2), (250000.0, 0.45)])
def test_needle_materials_from_50_to_250_GPa_and_nu_0_2_to_0_45(E, nu):
    """Stability sweep: Euler-Bernoulli within 5 %, symmetric, and the quadratic needle solved
    (the fixed-point iteration's divergence detected, Newton within 1 % of the elastica)."""
    nd = NeedleModel.build(length=100.0, diameter=needle_diameter(18), youngs_modulus=E, poissons_ratio=nu, sections=20)
    EI = E * nd.second_moment
    F = np.zeros((nd.sections + 1, 3))
    F[-1, 0] = 1.0 * EI / nd.length**2
    u = nd.deflect(F)
    assert abs(u[-1, 0] / (F[-1, 0] * nd.length**3 / (3 * EI)) - 1) < 0.05
    assert abs(u[-1, 1]) < 0.02 * abs(u[-1, 0])
    knots, _, info = nd.deflect_quadratic(F)
    assert info["converged"] and np.all(np.isfinite(knots))
    assert abs(knots[-1, 0] / nd.length - _elastica(1.0)[0]) < 0.01 * _elastica(1.0)[0]
