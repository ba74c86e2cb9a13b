"""Stage tag: voxel-element tagging of the reference slices."""

from __future__ import annotations

import numpy as np
import pytest

from brachyprep.pipeline.stages.tag import TagConfig, barycentric, pixel_positions, tag


@pytest.fixture(scope="module")
def sample(sample_build):
    return sample_build


def test_tags_reconstruct_every_voxel_with_valid_weights(sample):
    m, cs = sample.artifacts["renumber"], sample.artifacts["extract"]
    t = tag(m, cs, TagConfig(stride=4))
    assert t.element.shape == (12, 120, 160) and t.weights.shape == (12, 120, 160, 4)
    pos = pixel_positions(cs, 4)
    inside = t.element >= 0
    assert inside.mean() > 0.99  # the box is the image's field of view
    recon = np.einsum("...i,...ij->...j", t.weights[inside], m.points[m.tets[t.element[inside]]])
    assert np.abs(recon - pos[inside]).max() < 1e-6
    assert t.weights[inside].min() >= -1e-9 and t.weights[inside].max() <= 1 + 1e-9
    assert np.allclose(t.weights[inside].sum(axis=-1), 1.0)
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
