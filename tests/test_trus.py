"""TRUS synthesis of the deformed tissue (thesis 4.4-4.7) on the sample bundle."""

from __future__ import annotations

import numpy as np
import pytest

from brachyprep.runtime.errors import ConfigError
from brachyprep.runtime.simulate import Simulator
from brachyprep.runtime.trus import TrusSynthesizer, face_neighbours


@pytest.fixture(scope="module")
def synth(bundle):
    s = TrusSynthesizer(bundle)
    yield s
    s.close()


@pytest.fixture(scope="module")
def inserted(bundle):
    # node contacts: their point loads deform the tissue by mm near the needle, a hard case for the inverse
    # map (the default footprints spread the same forces: displacements of tenths of a mm)
    sim = Simulator(bundle, contact="node")
    res = list(sim.insert("D4", 40.0, 0.5))
    return sim, res[-1], sim.displacements()


def _brute_nominal(synth, u, z, pixels):
    """Reference for a few pixels: test every deformed tet (thesis Alg. 4.3 as written), in float64."""
    s = synth.slice_index(z)
    X, Y = synth.pixel_xy(s)
    pd = (synth.points + u)[synth.tets]
    J = np.stack([pd[:, 1] - pd[:, 0], pd[:, 2] - pd[:, 0], pd[:, 3] - pd[:, 0]], axis=2)
    Jinv = np.linalg.inv(J)
    out = []
    for i, j in pixels:
        x = np.array([X[i, j], Y[i, j], z])
        lam = np.einsum("kij,kj->ki", Jinv, x - pd[:, 0])
        w = np.concatenate([1 - lam.sum(1, keepdims=True), lam], axis=1)
        e = int(np.argmax(w.min(axis=1)))
        out.append(w[e] @ synth.points[synth.tets[e]] if w[e].min() > -1e-9 else x)
    return np.array(out)


def test_face_neighbours_are_mutual(bundle):
    tets = bundle.tets
    nb = face_neighbours(tets)
    inner = nb >= 0
    assert inner.sum() > 0.8 * nb.size
    k, f = np.nonzero(inner)
    assert np.all((nb[nb[k, f]] == k[:, None]).any(axis=1))  # symmetric adjacency
    # a face shared by neighbours: the 3 corners opposite each other's missing corner coincide
    shared = [len(set(tets[a]) & set(tets[b])) for a, b in zip(k[:200], nb[k[:200], f[:200]])]
    assert set(shared) == {3}


@pytest.mark.parametrize("order", ["nearest", "linear"])
def test_no_deformation_gives_the_acquired_slice_exactly(synth, order):
    for s in (0, 5, 11):
        img = synth.image(float(synth.slice_z[s]), None, order=order)
        assert np.array_equal(img, synth.volume[s])
    zero = np.zeros_like(synth.points)
    assert np.array_equal(synth.image(float(synth.slice_z[5]), zero), synth.volume[5])


def test_cubic_interpolation_reproduces_the_slice(synth):
    img = synth.image(float(synth.slice_z[5]), None, order="cubic")
    assert np.array_equal(img, synth.volume[5])  # the spline interpolates its knots (float32: within 3e-5)


def test_a_rigid_shift_of_the_tissue_shifts_the_image(synth):
    d = np.array([0.9, -0.54, 0.0])  # mm: 5 and 3 pixels
    u = np.tile(d, (len(synth.points), 1))
    z = float(synth.slice_z[6])
    X, st = synth.nominal_positions(z, u)
    s = synth.slice_index(z)
    px = np.stack(synth.pixel_xy(s), axis=-1)
    inside = np.ones(synth.shape, bool)
    inside[:10], inside[-10:], inside[:, :10], inside[:, -10:] = False, False, False, False
    assert np.abs(X[..., :2][inside] - (px - d[:2])[inside]).max() < 1e-4
    img = synth.image(z, u, order="nearest").astype(int)
    shifted = np.roll(np.roll(synth.volume[s].astype(int), -3, axis=0), 5, axis=1)  # content moves with the tissue
    assert np.array_equal(img[20:-20, 20:-20], shifted[20:-20, 20:-20])


def test_inverse_map_of_the_insertion_matches_a_brute_force_search(synth, inserted):
    _, r, u = inserted
    z = float(synth.slice_z[5])
    X, st = synth.nominal_positions(z, u)
    assert st["walked"] > 0 and st["outside"] < 0.01 * st["pixels"]
    rng = np.random.default_rng(7)
    pix = np.concatenate([rng.integers(0, 480, (60, 1)), rng.integers(0, 640, (60, 1))], axis=1)
    # and pixels right around the needle, where the deformation is largest
    c = synth.needle_crossing(z, r.knots)[0]
    s = synth.slice_index(z)
    jc = int(round((c[0] - synth.offset[s, 0]) / synth.spacing[1]))
    ic = int(round((c[1] - synth.offset[s, 1]) / synth.spacing[0]))
    pix = np.concatenate([pix, [[ic + di, jc + dj] for di in range(-8, 9, 4) for dj in range(-8, 9, 4)]])
    ref = _brute_nominal(synth, u, z, pix)
    got = X[pix[:, 0], pix[:, 1]].astype(float)
    assert np.abs(got - ref).max() < 2e-3  # float32 tables; measured ~1e-5 mm
    assert np.abs(u).max() > 0.5  # a real deformation (mm)
    assert st["tested"] < 0.8 * st["pixels"]  # the tag weights spared the others the inside test
    # a plane between acquired slices: no tag margins, starts from the nearest slice's tags
    z2 = z + 1.3
    X2, st2 = synth.nominal_positions(z2, u)
    assert "tested" not in st2
    ref2 = _brute_nominal(synth, u, z2, pix[:60])
    assert np.abs(X2[pix[:60, 0], pix[:60, 1]].astype(float) - ref2).max() < 2e-3


def test_map_stride_interpolates_the_map_with_a_small_error(synth, inserted):
    _, _, u = inserted
    z = float(synth.slice_z[5])
    tb = synth._tables(z, u)
    exact, _ = synth._map_rows(tb, slice(None))
    strided, st = synth._map_rows(tb, slice(None), 2)
    err = np.linalg.norm(exact - strided, axis=-1)
    assert st["pixels_mapped"] < 0.3 * st["pixels"]
    assert np.median(err) < 1e-4 and np.mean(err > 0.05) < 0.01


def test_needle_overlay_is_a_bright_spot_at_the_crossing_with_a_tail_away_from_the_probe(synth, inserted):
    _, r, u = inserted
    z = float(synth.slice_z[5])
    plain = synth.image(z, u).astype(int)
    img = synth.image(z, u, needle=r.knots).astype(int)
    c = synth.needle_crossing(z, r.knots)[0]
    s = synth.slice_index(z)
    j = int(round((c[0] - synth.offset[s, 0]) / synth.spacing[1]))
    i = int(round((c[1] - synth.offset[s, 1]) / synth.spacing[0]))
    assert img[i, j] == 255
    changed = np.argwhere(img != plain)
    assert len(changed) > 50
    assert np.abs(changed - [i, j]).max() < 60  # only near the needle
    # the probe is below (larger y): the comet tail extends upwards (smaller rows)
    tail = changed[changed[:, 0] < i - 10]
    assert len(tail) > 5 and np.abs(tail[:, 1] - j).max() < 15
    assert not np.any(changed[:, 0] > i + 10)
    none = synth.image(z, u, needle=r.knots + [0, 0, 500.0])  # needle entirely beyond the plane
    assert np.array_equal(none, plain.astype(np.uint8))


def test_direct_approach_agrees_with_the_inverted_one_in_the_bulk(synth, inserted):
    _, _, u = inserted
    z = float(synth.slice_z[5])
    inv = synth.image(z, u, order="nearest").astype(float)
    direct = synth.direct_image(z, u)
    diff = np.abs(inv - direct)
    assert np.median(diff) == 0.0 or np.mean(diff) < 0.5 * np.mean(np.abs(inv - inv.mean()))
    assert np.array_equal(synth.direct_image(z, np.zeros_like(u)), synth.volume[5].astype(np.float32))


def test_bad_interpolation_is_a_config_error(synth):
    with pytest.raises(ConfigError, match="interpolation"):
        synth.image(0.0, None, order="sinc")


def test_hand_written_trilinear_and_nearest_equal_scipy_map_coordinates(synth):
    """The GIL-free interpolation against scipy.ndimage.map_coordinates, inside and beyond the volume."""
    from scipy import ndimage

    rng = np.random.default_rng(3)
    S, R, C = synth.volume.shape
    coords = np.stack([rng.uniform(-2, S + 1, 20000), rng.uniform(-5, R + 5, 20000), rng.uniform(-5, C + 5, 20000)])
    coords[:, :50] = np.array([[S - 1], [R - 1], [C - 1]])  # the far corner exactly
    vol = synth.volume.astype(np.float32)
    lin = synth._interp(coords.astype(np.float32), "linear")
    ref = ndimage.map_coordinates(vol, coords.astype(np.float32), order=1, mode="nearest")
    assert np.abs(lin - ref).max() < 1e-3
    near = synth._interp(coords, "nearest")
    ref0 = ndimage.map_coordinates(vol, coords, order=0, mode="nearest")
    assert np.mean(near == ref0) > 0.999  # they may round exact halves differently


def test_a_deformed_tet_squashed_flat_does_not_stop_the_synthesis(synth):
    """A singular deformed Jacobian raised LinAlgError in the table fill (issue 17); a flat tet now holds
    no pixel and the frame is made."""
    z = float(synth.slice_z[5])
    P, T = synth.points, synth.tets
    c = P[T].mean(axis=1)
    e = int(np.argmin(np.abs(c[:, 2] - z) + 1e3 * (np.abs(P[T][:, :, 2] - z).min(axis=1) > 3)))  # near the slice
    u = np.zeros_like(P)
    u[T[e, 3]] = P[T[e, 0]] - P[T[e, 3]]  # corner 3 onto corner 0 (two nodes relocated onto one tip image)
    pd = (P + u)[T[e]]
    assert np.linalg.det(np.stack([pd[1] - pd[0], pd[2] - pd[0], pd[3] - pd[0]], axis=1)) == 0.0
    img = synth.image(z, u, order="nearest")
    s = synth.slice_index(z)
    assert img.shape == synth.volume[s].shape
    assert np.mean(img == synth.volume[s]) > 0.95  # one node moved: the rest of the frame is the slice


def _stored_weights_bundle(sample_build, path):
    """The sample's bundle written with bundle.tag_weights = "stored" (as format 1.x bundles have them)."""
    from brachyprep.pipeline.engine.build import resolve_scene
    from brachyprep.pipeline.stages.bundle import artifact_inputs, write_bundle
    from brachyprep.samples.generate import sample_dir

    scene = resolve_scene(sample_dir(), None, {"bundle": {"tag_weights": "stored"}})
    write_bundle(
        path, **artifact_inputs(sample_build.artifacts), scene=scene.data, scene_sha256=scene.digest, provenance={}
    )
    return path


def test_derived_tag_weights_give_the_images_the_stored_ones_give(bundle, sample_build, tmp_path):
    """The default bundle stores no tag weights (94 MB of the sample's 115 before format 2.0): the runtime
    derives them, bit for bit, so every image is the same as from a bundle that stores them."""
    from brachyprep.runtime.bundle import open_bundle

    path = _stored_weights_bundle(sample_build, tmp_path / "stored.vtkhdf")
    assert "/tags/weights" not in bundle
    assert path.stat().st_size > 4 * sample_build.outdir.joinpath("bundle.vtkhdf").stat().st_size
    with open_bundle(path) as stored:
        assert "/tags/weights" in stored
        for s in (0, 5, 11):
            assert np.array_equal(stored.tag_weights(s), bundle.tag_weights(s))
        sim = Simulator(bundle)
        res = list(sim.insert("D4", 35.0, 5.0))
        u, nominal = sim.displacements(), sim.nominal_points()
        a, b = TrusSynthesizer(bundle, threads=1), TrusSynthesizer(stored, threads=1)
        try:
            for z in (a.plane_behind(float(res[-1].tip[2])), float(res[-1].tip[2]) - 1.3, 20.0):
                for order in ("nearest", "linear", "cubic"):
                    ia = a.image(z, u, order=order, needle=res[-1].knots, nominal=nominal)
                    ib = b.image(z, u, order=order, needle=res[-1].knots, nominal=nominal)
                    assert np.array_equal(ia, ib), (z, order)
        finally:
            a.close()
            b.close()


def test_a_format_1_bundle_with_int32_tags_and_stored_weights_still_reads(sample_build, tmp_path):
    import h5py

    from brachyprep.runtime.bundle import open_bundle, sha256_of, validate
    from brachyprep.runtime.bundlecheck import ATTRIBUTES_DIGEST, attributes_digest

    path = _stored_weights_bundle(sample_build, tmp_path / "v1.vtkhdf")
    with h5py.File(path, "r+") as f:
        el = f["/tags/element"][()].astype(np.int32)
        del f["/tags/element"]
        ds = f.create_dataset("/tags/element", data=el, chunks=(1, 120, 640), compression="gzip")
        ds.attrs["sha256"] = sha256_of(el)
        f.attrs["format_version"] = "1.4.0"
        f.attrs[ATTRIBUTES_DIGEST] = attributes_digest(f)
    assert validate(path).ok, validate(path).violations
    with open_bundle(path) as b:
        assert b.format_version == "1.4.0" and b.read("/tags/element").dtype == np.int32
        synth = TrusSynthesizer(b, threads=1)
        img = synth.image(20.0, np.zeros((len(b.fe_points), 3)))
        synth.close()
        assert np.array_equal(img, b.read("/images/pixels")[synth.slice_index(20.0)])


def test_warming_the_planes_fills_their_tables_and_changes_no_image(bundle, inserted):
    """warm() makes what a plane's first frame would (each pixel's start element, the elements the tags
    start in), for the planes asked for only; the frames are bit-identical to an unwarmed synthesiser's."""
    sim, r, u = inserted
    cold, warm = TrusSynthesizer(bundle, threads=1), TrusSynthesizer(bundle, threads=1)
    try:
        planes = [float(z) for z in warm.slice_z[2:5]]
        assert warm.warm(planes) > 0
        done = {k[1] for k in warm._tags if isinstance(k, tuple) and k[0] == "elements"}
        assert done == {warm.slice_index(z) for z in planes}
        for z in planes + [float(warm.slice_z[-1])]:  # the last plane was not warmed
            a = cold.image(z, u, needle=r.knots, nominal=sim.nominal_points())
            b = warm.image(z, u, needle=r.knots, nominal=sim.nominal_points())
            assert np.array_equal(a, b), z
    finally:
        cold.close()
        warm.close()
