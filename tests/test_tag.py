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
