"""Stage tag: voxel-element tagging of the reference slices."""

from __future__ import annotations

import numpy as np
import pytest

from brachyprep.pipeline.stages.tag import TagConfig, barycentric, locate_planes, pixel_positions, tag, tag_weights
from brachyprep.runtime.fem import shape_gradients
from brachyprep.runtime.geometry import slice_weights


@pytest.fixture(scope="module")
def sample(sample_build):
    return sample_build


def test_tags_reconstruct_every_voxel_with_valid_weights(sample):
    m, cs = sample.artifacts["renumber"], sample.artifacts["extract"]
    t = tag(m, cs, TagConfig(stride=4))
    w = tag_weights(m, cs, t)
    assert t.element.shape == (12, 120, 160) and w.shape == (12, 120, 160, 4)
    assert t.element.dtype == np.int16  # the smallest type that holds the 3,5xx tets and -1
    pos = pixel_positions(cs, 4)
    inside = t.element >= 0
    assert inside.mean() > 0.99  # the box is the image's field of view
    recon = np.einsum("...i,...ij->...j", w[inside], m.points[m.tets[t.element[inside]]])
    assert np.abs(recon - pos[inside]).max() < 1e-6
    assert t.checks["reconstruction_error_mm"] < 1e-6 and t.checks["weight_min"] >= -1e-9
    assert w[inside].min() >= -1e-9 and w[inside].max() <= 1 + 1e-9
    assert np.allclose(w[inside].sum(axis=-1), 1.0)
    assert np.all(w[~inside] == 0)
    # the tagged element's region agrees with the contours: the prostate centre is prostate tissue
    k = 5
    c = cs.structure("prostate").planes[k].loops[0].points.mean(axis=0)
    i, j = (
        int(round(c[1] / cs.images.geometry.pixel_spacing[0] / 4)),
        int(round(c[0] / cs.images.geometry.pixel_spacing[1] / 4)),
    )
    assert m.region_names[m.region[t.element[k, i, j]]] in ("prostate", "urethra")
    assert t.summary()["outside"] == int((~inside).sum())


def test_raster_and_vtk_locators_agree_and_face_pixels_get_one_element(sample):
    m, cs = sample.artifacts["renumber"], sample.artifacts["extract"]
    r = tag(m, cs, TagConfig(stride=4, method="raster"))
    v = tag(m, cs, TagConfig(stride=4, method="vtk"))
    assert r.checks["method"] == "raster" and v.checks["method"] == "vtk"
    both = (r.element >= 0) & (v.element >= 0)
    assert both.sum() == (v.element >= 0).sum()  # raster finds every pixel VTK finds
    diff = both & (r.element != v.element)
    # the sample's tiled nodes lie on the slice planes, so many pixels sit on faces shared by two tets;
    # where the locators differ, the pixel is on the common boundary of both tets (weights ~0)
    assert 0 < diff.sum() < 0.05 * both.sum()
    pos = pixel_positions(cs, 4)[diff]
    wr = barycentric(m.points, m.tets, r.element[diff], pos)
    wv = barycentric(m.points, m.tets, v.element[diff], pos)
    assert wr.min() >= -1e-9 and wv.min() >= -1e-9 and np.abs(wr.min(axis=1)).max() < 1e-9
    # ownership is deterministic: the same element on a re-run
    assert np.array_equal(tag(m, cs, TagConfig(stride=4)).element, r.element)


def test_without_images_there_is_nothing_to_tag(sample):
    import dataclasses

    cs = dataclasses.replace(sample.artifacts["extract"], images=None)
    t = tag(sample.artifacts["renumber"], cs, TagConfig())
    assert t.element.size == 0 and "no voxels to tag" in t.warnings[0]


def test_the_derived_weights_are_the_rasteriser_s_bit_for_bit(sample):
    """The bundle stores each pixel's tet only; the runtime derives its weights (slice_weights).  They must be
    exactly the weights the rasteriser compared when it chose the tet (else a pixel's margin, or a 10-node
    model's sub-tet, could change with the storage), on every slice at stride 1."""
    m, cs = sample.artifacts["renumber"], sample.artifacts["extract"]
    t = sample.artifacts["tag"]
    g = cs.images.geometry
    grads, _ = shape_gradients(m.points, m.tets)
    step = (g.pixel_spacing[0], g.pixel_spacing[1])
    for s in range(len(g.slice_z)):
        z, origin = g.slice_z[s : s + 1], g.slice_offset[s : s + 1]
        el, w = locate_planes(m.points, m.tets, z, origin, step, (g.rows, g.columns))
        assert np.array_equal(el[0], t.element[s])
        derived = slice_weights(m.points, m.tets, grads, t.element[s], g.slice_z[s], g.slice_offset[s], step)
        assert np.array_equal(derived, w[0]), s  # bit for bit, not allclose


def test_tags_and_images_are_cropped_to_the_mesh_box(tmp_path):
    """A series that reaches past the model (as a CT's does past the pelvis): the tags and the bundle's
    images hold only the slices, rows and columns the mesh box covers (plus one beyond), and TRUS images
    of the crop are those of the whole series over the same pixels."""
    from brachyprep.pipeline.engine.build import build
    from brachyprep.runtime.bundle import open_bundle, validate
    from brachyprep.runtime.trus import TrusSynthesizer
    from brachyprep.samples.synthetic import circle, make_patient

    zs = list(np.arange(-30.0, 62.5, 2.5))  # 37 slices; the prostate is drawn on 0 .. 30 mm
    prostate = {z: [circle(40.0, 38.0, 14.0 - 0.004 * (z - 15.0) ** 2, n=28)] for z in np.arange(0.0, 32.5, 2.5)}
    patient = make_patient(tmp_path / "p", {"Prostate": prostate}, slice_z=zs, size=(160, 180), texture_seed=3)
    scene = {"box": {"inplane": "structures", "inplane_margin": 6.0}}
    cache = tmp_path / "cache"
    crop = build(patient, outdir=tmp_path / "crop", cache_dir=cache, scene_overrides=scene)
    whole = build(
        patient, outdir=tmp_path / "whole", cache_dir=cache, scene_overrides={**scene, "tag": {"crop": "none"}}
    )
    assert set(whole.ran) == {"tag", "bundle"}  # the mesh and K^-1 are the crop build's
    w = crop.artifacts["tag"].window
    assert w.source_shape == (37, 160, 180) and not w.whole
    # the box: the contoured planes +- box.axial_margin along z, the prostate +- 6 mm in-plane (0.5 mm pixels)
    lo, hi = crop.artifacts["renumber"].points.min(axis=0), crop.artifacts["renumber"].points.max(axis=0)
    kept_z = crop.artifacts["extract"].images.geometry.slice_z[w.slices[0] : w.slices[1]]  # scene z
    assert kept_z[1] >= lo[2] and kept_z[0] < lo[2] and kept_z[-2] <= hi[2] and kept_z[-1] > hi[2]
    assert 0 < w.rows[0] and w.rows[1] < 160 and 0 < w.columns[0] and w.columns[1] < 180
    assert (w.rows[1] - w.rows[0]) * 0.5 == pytest.approx(hi[1] - lo[1] + 1.5, abs=1.0)
    with open_bundle(crop.outdir / "bundle.vtkhdf") as b, open_bundle(whole.outdir / "bundle.vtkhdf") as full:
        shape = b.read("/images/pixels").shape
        assert shape == (w.slices[1] - w.slices[0], w.rows[1] - w.rows[0], w.columns[1] - w.columns[0])
        assert list(b.attrs("/images")["window_start"]) == list(w.start)
        assert full.read("/images/pixels").shape == (37, 160, 180)
        assert np.array_equal(
            b.read("/images/pixels"),
            full.read("/images/pixels")[w.slices[0] : w.slices[1]][
                :, w.rows[0] : w.rows[1], w.columns[0] : w.columns[1]
            ],
        )
        assert np.prod(shape) < 0.4 * 37 * 160 * 180
        p = b.fe_points
        u = np.c_[0.4 * np.sin(p[:, 1] / 7.0), 0.3 * np.cos(p[:, 0] / 9.0), 0.2 * np.sin(p[:, 2] / 5.0)]
        a, c = TrusSynthesizer(b, threads=1), TrusSynthesizer(full, threads=1)
        for z in lo[2] + np.array([0.1, 0.43, 0.8]) * (hi[2] - lo[2]):  # planes in the box
            ia, ic = a.image(z, u), c.image(z, u)[w.rows[0] : w.rows[1], w.columns[0] : w.columns[1]]
            diff = np.abs(ia.astype(int) - ic)
            # the crop's pixel positions are offset + j dc from a moved offset: equal to rounding, not bit for bit
            assert diff.max() <= 1 and np.mean(diff == 0) > 0.999, (z, diff.max(), np.mean(diff == 0))
        a.close()
        c.close()
    assert validate(crop.outdir / "bundle.vtkhdf").ok
