"""The needle's contact footprint (runtime/footprint.py): a Gaussian load over the corner hat functions, whose
compliance converges under mesh refinement where a point load's does not."""

from __future__ import annotations

import numpy as np
import pytest

from brachyprep.benchmarks.bench_contact import SIGMAS, cube_compliances, kuhn_block
from brachyprep.runtime.footprint import FootprintIntegrator, PathFootprints


def test_footprint_weights_are_a_unit_load_centred_on_the_point():
    """Deep inside the mesh the weights sum to 1 and their centre of mass is the point (the hat functions
    reproduce linear fields, and the Gaussian's mean is its centre); at a face, half of it is outside."""
    g, tets = kuhn_block(6, 30.0)
    fi = FootprintIntegrator(g, tets)
    x = np.array([14.3, 15.8, 13.9])
    for sigma in (1.0, 2.0, 3.0):
        W, share = fi.weights(x, sigma)
        assert abs(share - 1.0) < 2e-3 and abs(W.sum() - share) < 1e-12
        assert np.linalg.norm(W @ g / W.sum() - x) < 2e-3 * sigma
    _, share = fi.weights(np.array([15.0, 15.0, 0.0]), 2.0)
    assert abs(share - 0.5) < 2e-3


def test_the_default_integration_is_within_2e_3_of_a_fine_one(bundle, monkeypatch):
    """The per-tet conical rules (orders 3-6, 3 sigma) against 6 sigma and orders up to 16, on the
    sample's mesh at the prostate (measured 1.3e-3)."""
    import brachyprep.runtime.footprint as F
    from brachyprep.runtime.tolerances import Tolerances, tol

    fi = FootprintIntegrator(bundle.points, bundle.tets)
    pro = bundle.region == bundle.region_names.index("prostate")
    x = bundle.points[np.unique(bundle.tets[pro])].mean(axis=0)
    W, _ = fi.weights(x, 3.0)
    fine = {"footprint_cutoff": 6.0, "footprint_points_per_sigma": 3.0, "footprint_orders": (3, 16)}
    monkeypatch.setattr(F, "tol", Tolerances(**{**tol.__dict__, **fine}))
    ref, _ = fi.weights(x, 3.0)
    assert np.linalg.norm(W - ref) / np.linalg.norm(ref) < 2e-3


def test_footprints_along_a_prepared_path_match_the_integrated_ones(bundle):
    """PathFootprints (the lattice of weights and gradients the simulator prepares along a hole's path):
    at 200 random points within reach of D4's path on the sample, the weights within 2 % L1 of the
    integrated ones (measured median 0.46 %, worst 1.56 %), their share inside within 0.3 % and the load's
    centre within 0.05 mm (measured 0.046); off the path and past its ends: None (the simulator integrates)."""
    from brachyprep.runtime.simulate import Simulator

    sim = Simulator(bundle)
    fi = FootprintIntegrator(bundle.points, bundle.tets)
    base, R = sim.pose("D4", 0.0)
    entry, axis = base + sim.needle.length * R[:, 2], R[:, 2]
    length = sim.max_depth("D4")
    path = PathFootprints.along(fi, entry, axis, length, 3.0)
    rng = np.random.default_rng(0)
    errors = []
    for _ in range(200):
        side = rng.normal(size=3)
        side -= (side @ axis) * axis
        side *= rng.uniform(0, 0.6) / np.linalg.norm(side)
        x = entry + rng.uniform(0, length) * axis + side
        got = path.weights(x)
        assert got is not None  # 0.6 mm off the axis, at most 0.375 mm from a lattice point: within reach
        W, m = got
        ref, m_ref = fi.weights(x, 3.0)
        errors.append(
            [
                np.abs(W / m - ref / m_ref).sum(),
                abs(m / m_ref - 1.0),
                np.linalg.norm((W / m - ref / m_ref) @ bundle.points),
            ]
        )
    e = np.array(errors)
    assert e[:, 0].max() < 0.02 and e[:, 1].max() < 3e-3 and e[:, 2].max() < 0.05, e.max(axis=0)
    assert path.weights(entry + 10.0 * axis + 2.0 * np.cross(axis, [1.0, 0.0, 0.0])) is None  # 2 mm off
    assert path.weights(entry - 1.0 * axis) is None and path.weights(entry + (length + 1.0) * axis) is None


def test_the_footprint_compliance_converges_where_the_point_load_does_not():
    """A 30 mm cube held on all faces, h 5 -> 3.75 mm (6 and 8 cubes a side): at three points the
    compliance under the default footprint (sigma 3 mm) changes by under 3 % (measured at most 1.3 %), a
    point load's grows by about 1.4x (like 1/h: it has no limit).  The footprint must be resolved: at
    sigma 2 mm the same meshes differ by up to 12 % (benchmarks/results_contact.md)."""
    from brachyprep.runtime.simulate import FOOTPRINT_SIGMA

    coarse, _, _ = cube_compliances(6)
    fine, _, _ = cube_compliances(8)
    j = SIGMAS.index(FOOTPRINT_SIGMA)
    assert np.abs(fine[:, j] / coarse[:, j] - 1.0).max() < 0.03, (coarse[:, j], fine[:, j])
    assert np.all(fine[:, 0] / coarse[:, 0] > 1.3)


@pytest.mark.slow
def test_the_footprint_reference_is_the_same_element_as_ours_and_the_runtime_is_near_it(sample_build, bundle):
    """The bench's reference for the sample's footprint compliance (scikit-fem's P2 under the consistent
    Gaussian load, benchmarks/accuracy.footprint_reference) is checked here unrefined against our own
    10-node K under the same load (two implementations of one discretisation: measured within 0.13 %),
    and the runtime's corner-weight compliance W K^-1 W^T against it at three points on D4 (measured
    1.02-1.08x at sigma 3 mm: the vertex-only load is a little more compliant than the consistent one;
    the bench compares both with the reference refined once)."""
    from brachyprep.benchmarks.accuracy import footprint_reference
    from brachyprep.benchmarks.bench_contact import _consistent_compliances, footprint_compliances
    from brachyprep.runtime.simulate import Simulator

    support = sample_build.artifacts["mesh"].surface_report["support"]
    sim = Simulator(bundle)
    x, y = sim.hole_xy("D4")
    pts = np.array([[x, y, z] for z in (15.0, 25.0, 35.0)])
    ref, _ = footprint_reference(bundle, tuple(support["faces"]), tuple(support["structures"]), pts, (3.0,), refine=0)
    ours = _consistent_compliances(bundle, pts, (3.0,))
    assert np.abs(ours / ref - 1.0).max() < 0.005, (ours, ref)
    r = footprint_compliances(sim, pts) / ref[0]
    assert 0.97 < r.min() and r.max() < 1.2, r
