"""K's element formulations against references we did not write (Lamé's thick sphere, exact) and
the invariants every element must keep; the tet4-anp option through the build and the runtime."""

from __future__ import annotations

import numpy as np
import pytest

from brachyprep.benchmarks.accuracy import lame_sphere_error, sphere_octant
from brachyprep.runtime import fem
from brachyprep.runtime.geometry import right_handed


def _kuhn_block(n: int = 4, h: float = 2.0):
    g = np.stack(np.meshgrid(*[np.arange(n + 1.0)] * 3, indexing="ij"), -1).reshape(-1, 3) * h
    idx = np.arange((n + 1) ** 3).reshape(n + 1, n + 1, n + 1)
    tets = []
    for i in range(n):
        for j in range(n):
            for k in range(n):
                c = [idx[i + a, j + b, k + cc] for a in (0, 1) for b in (0, 1) for cc in (0, 1)]
                tets += [
                    [c[q] for q in path]
                    for path in ((0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7))
                ]
    tets, _ = right_handed(g, np.array(tets), degenerate=0.0)
    return g, tets


@pytest.mark.parametrize("nu", [0.3, 0.49, 0.4999])
def test_anp_keeps_symmetry_rigid_modes_and_passes_the_patch_test(nu):
    g, tets = _kuhn_block()
    region = (g[tets].mean(axis=1)[:, 0] > 4.0).astype(int)  # two materials meeting inside
    E = np.where(region == 1, 0.06, 0.6)
    K = fem.assemble_stiffness_anp(g, tets, E, np.full(len(tets), nu), region)
    K4 = fem.assemble_stiffness(g, tets, E, np.full(len(tets), nu))
    scale = abs(K).max()
    assert abs(K - K.T).max() < 1e-12 * scale
    for u in (np.tile([1.0, -2.0, 0.5], (len(g), 1)), np.cross([0.1, 0.2, 0.3], g)):
        assert np.abs(K @ u.ravel()).max() < 1e-10 * scale * np.abs(u).max()
    # uniform strain: no interior force (the patch test), and the same boundary forces as TET4, per material
    eps = np.array([[1e-3, 2e-4, 0.0], [2e-4, -5e-4, 1e-4], [0.0, 1e-4, 3e-4]])
    u = (g @ eps.T).ravel()
    f, f4 = (K @ u).reshape(-1, 3), (K4 @ u).reshape(-1, 3)
    inner = np.all((g > 0) & (g < 8.0), axis=1) & (np.abs(g[:, 0] - 4.0) > 1e-9)
    assert np.abs(f[inner]).max() < 1e-12 * np.abs(f).max()
    assert np.abs(f - f4).max() < 1e-12 * np.abs(f4).max()
    # positive definite once held: the smallest eigenvalues of the held block are positive
    free = np.setdiff1d(np.arange(3 * len(g)), fem.node_dofs(np.flatnonzero(g[:, 2] == 0)))
    assert np.linalg.eigvalsh(K[free][:, free].toarray()).min() > 0


@pytest.fixture(scope="module")
def sphere():
    return sphere_octant(10.0, 20.0, 2.5)


def test_lame_sphere_tet4_locks_and_anp_does_not(sphere):
    """Lamé's thick sphere (exact solution), h = 2.5 mm, 470 nodes: the error of each element."""
    err = {
        (el, nu): lame_sphere_error(el, nu, 2.5, mesh=sphere)["error_rel_l2"]
        for el in fem.ELEMENTS
        for nu in (0.3, 0.49, 0.499)
    }
    # compressible: both converge alike (measured 5.7 % and 4.0 %: the faceted inner surface dominates)
    assert err["tet4", 0.3] < 0.08 and err["tet4-anp", 0.3] < 0.06
    # nearly incompressible: TET4 locks (28 %, 66 % measured), ANP stays near its compressible error (6.4 %, 7.7 %)
    assert err["tet4", 0.49] > 0.2 and err["tet4", 0.499] > 0.5
    assert err["tet4-anp", 0.49] < 0.09 and err["tet4-anp", 0.499] < 0.1
    assert err["tet4-anp", 0.499] < 0.2 * err["tet4", 0.499]


def test_anp_converges_on_the_sphere_at_nu_0499():
    coarse = lame_sphere_error("tet4-anp", 0.499, 4.0)["error_rel_l2"]
    fine = lame_sphere_error("tet4-anp", 0.499, 2.5)["error_rel_l2"]
    assert fine < 0.5 * coarse  # measured 21 % -> 7.7 % (h 4 -> 2.5 mm)


def test_the_anp_option_through_the_build_the_bundle_and_the_runtime(sample_build, tmp_path):
    from brachyprep.pipeline.engine.build import build
    from brachyprep.runtime.bundle import BUNDLE_FILE_NAME, open_bundle, validate
    from brachyprep.runtime.errors import ConfigError
    from brachyprep.runtime.simulate import Simulator
    from brachyprep.samples.generate import sample_dir

    res = build(sample_dir(), outdir=tmp_path / "anp", scene_overrides={"kinv": {"element": "tet4-anp"}})
    assert "kinv" in res.ran
    k, k4 = res.artifacts["kinv"], sample_build.artifacts["kinv"]
    assert k.element == "tet4-anp" and k4.element == "tet4" and np.array_equal(k.nodes, k4.nodes)
    assert not any("lock" in w for w in res.warnings)  # the locking warning is TET4's
    # less stiff than TET4 at nu = 0.49: the compliance at the stored nodes grows
    cols = 3 * np.arange(len(k.nodes))  # each stored node's x column, at its own x dof
    d, d4 = k.block[3 * k.nodes, cols], k4.block[3 * k4.nodes, cols]
    assert np.all(d > 0) and np.median(d / d4) > 2.0  # measured 2.9 (2.3-5.0): the point compliance
    path = res.outdir / BUNDLE_FILE_NAME
    assert validate(path).ok
    with open_bundle(path) as b:
        assert b.attrs("/fem")["element"] == "tet4-anp"
        with pytest.raises(ConfigError, match="remesh='exact' updates K element by element"):
            Simulator(b, remesh="exact")
        r = list(Simulator(b).insert("D4", 30.0, 0.5))[-1]
        assert np.isfinite(r.force).all() and r.axial_force > 0


@pytest.mark.slow
def test_on_the_sample_anp_is_closer_than_tet4_to_an_independent_p2_solution(tmp_path):
    """scikit-fem's P2 on the sample's own mesh (box faces held; the bench's 27 loads) as the reference:
    measured tet4 39 % / 0.64x, tet4-anp 11 % / 0.94x (medians).  The bench refines the reference once."""
    from brachyprep.benchmarks.accuracy import p2_reference
    from brachyprep.benchmarks.report import reference_displacements
    from brachyprep.pipeline.engine.build import build
    from brachyprep.runtime.bundle import BUNDLE_FILE_NAME, open_bundle
    from brachyprep.samples.generate import sample_dir

    faces = ("zmin", "zmax", "ymin")
    errors, amplitudes, ref = {}, {}, None
    for element in fem.ELEMENTS:
        over = {"kinv": {"element": element}, "fixed": {"method": "box_faces", "box_faces": list(faces)}}
        r = build(sample_dir(), outdir=tmp_path / element, scene_overrides=over)
        with open_bundle(r.outdir / BUNDLE_FILE_NAME) as b:
            pro = np.unique(b.tets[b.region == b.region_names.index("prostate")])
            if ref is None:
                p2, _ = p2_reference(b, faces)
                ref = p2[:, pro].reshape(27, -1)
                assert np.abs(p2[:, b.read("/fem/fixed_nodes")]).max() == 0.0  # held in P2 too
            u = reference_displacements(b)[:, pro].reshape(27, -1)
        errors[element] = np.median(np.linalg.norm(u - ref, axis=1) / np.linalg.norm(ref, axis=1))
        amplitudes[element] = np.median(np.linalg.norm(u, axis=1) / np.linalg.norm(ref, axis=1))
    assert errors["tet4"] > 0.3 and amplitudes["tet4"] < 0.7  # TET4 locks at nu = 0.49
    assert errors["tet4-anp"] < 0.15 and 0.85 < amplitudes["tet4-anp"] < 1.05
