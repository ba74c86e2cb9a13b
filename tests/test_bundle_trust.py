"""A bundle is trusted only when it is whole: links, storage and virtual datasets that reach outside the
file, content changed with recomputed checksums, out-of-range parameters, oversized attributes and
declared sizes, and deep nesting are refused by ``validate`` (a listed line, exit 2) and by the runtime
(``open_bundle`` / the simulator: BundleFormatError before the first step)."""

from __future__ import annotations

import re
import shutil
import time

import h5py
import numpy as np
import pytest

from brachyprep.cli.main import main
from brachyprep.runtime.bundle import BUNDLE_FILE_NAME, open_bundle, sha256_of, validate
from brachyprep.runtime.bundlecheck import ATTRIBUTES_DIGEST, attributes_digest
from brachyprep.runtime.errors import BundleFormatError
from brachyprep.runtime.simulate import Simulator
from brachyprep.runtime.tolerances import tol


@pytest.fixture()
def copy(sample_bundle, tmp_path):
    dst = tmp_path / BUNDLE_FILE_NAME
    shutil.copy(sample_bundle, dst)
    return dst


def _reseal(f) -> None:
    """Recompute the attribute checksum, as an attacker who knows the format would."""
    f.attrs[ATTRIBUTES_DIGEST] = attributes_digest(f)


def _replace(f, path: str, data) -> None:
    """Replace a dataset's values, with a matching sha256 and a resealed attribute checksum."""
    attrs = dict(f[path].attrs)
    del f[path]
    ds = f.create_dataset(path, data=data)
    for k, v in attrs.items():
        ds.attrs[k] = v
    ds.attrs["sha256"] = sha256_of(data)
    _reseal(f)


def _refused(path, expect: str) -> None:
    res = validate(path)
    assert any(expect in v for v in res.violations), res.violations
    with pytest.raises(BundleFormatError, match=re.escape(expect)):
        with open_bundle(path) as b:
            Simulator(b)


def test_an_external_link_with_a_matching_checksum_is_refused(copy, tmp_path):
    other = tmp_path / "other.h5"
    with h5py.File(copy, "r") as f:
        block = f["/fem/kinv/block"][()] * 3
        attrs = dict(f["/fem/kinv/block"].attrs)
    with h5py.File(other, "w") as g:
        ds = g.create_dataset("block", data=block)
        for k, v in attrs.items():
            ds.attrs[k] = v
        ds.attrs["sha256"] = sha256_of(block)
    with h5py.File(copy, "r+") as f:
        del f["/fem/kinv/block"]
        f["/fem/kinv/block"] = h5py.ExternalLink(str(other), "block")
        _reseal(f)
    _refused(copy, "/fem/kinv/block: is an external link to")


def test_external_raw_storage_is_refused(copy, tmp_path):
    outside = tmp_path / "outside.bin"
    outside.write_bytes(np.arange(1000, dtype=np.uint8).tobytes())
    with h5py.File(copy, "r+") as f:
        f.create_dataset("/provenance/leak", shape=(1000,), dtype=np.uint8, external=[(str(outside), 0, 1000)])
    _refused(copy, "/provenance/leak: stores its bytes in an external file")


def test_a_virtual_dataset_is_refused(copy, tmp_path):
    src = tmp_path / "src.h5"
    with h5py.File(src, "w") as g:
        g["pts"] = np.zeros((10, 3))
    with h5py.File(copy, "r+") as f:
        layout = h5py.VirtualLayout(shape=(10, 3), dtype=np.float64)
        layout[:] = h5py.VirtualSource(str(src), "pts", shape=(10, 3))
        f.create_virtual_dataset("/provenance/virtual", layout)
    _refused(copy, "/provenance/virtual: is a virtual dataset")


def test_a_soft_link_and_a_broken_link_are_listed_not_crashed_on(copy):
    with h5py.File(copy, "r+") as f:
        del f["/regions/names"]
        f["/regions/names"] = h5py.SoftLink("/nowhere")
    res = validate(copy)
    assert any("/regions/names: is a soft link to /nowhere" in v for v in res.violations), res.violations
    assert main(["validate", str(copy)]) == 2


def test_k_inverse_rewritten_in_place_stops_the_simulator_before_the_first_step(copy):
    """fletcher32 is recomputed by HDF5 on a rewrite, the SHA-256 is not: the runtime must hash K^-1.
    The rows scaled are a free node's (a fixed node's rows are zero and would not change)."""
    with h5py.File(copy, "r+") as f:
        ds = f["/fem/kinv/block"]
        k = int(np.argmax(np.abs(ds[()]).max(axis=1)))
        ds[k, :] = ds[k, :] * 1.5
    with open_bundle(copy) as b, pytest.raises(BundleFormatError, match="/fem/kinv/block fails its checksum"):
        Simulator(b)


@pytest.mark.parametrize(
    "path, fn, expect",
    [
        ("/VTKHDF/Points", lambda a: np.where(np.arange(a.size).reshape(a.shape) == 5, np.nan, a), "1 NaN/inf values"),
        ("/regions/puncture_force", lambda a: np.where(np.arange(a.size) == 0, np.nan, a), "1 NaN/inf values"),
        ("/regions/puncture_force", lambda a: a * 1e6, "above the maximum 1000"),
        ("/VTKHDF/Points", lambda a: a * 1e5, "below the minimum -10000"),
    ],
)
def test_values_changed_with_recomputed_checksums_are_refused(copy, path, fn, expect):
    with h5py.File(copy, "r+") as f:
        _replace(f, path, fn(f[path][()]))
    _refused(copy, path)
    _refused(copy, expect)


def test_a_parameter_the_runtime_does_not_read_is_still_range_checked_by_validate(copy):
    with h5py.File(copy, "r+") as f:
        _replace(f, "/regions/poissons_ratio", f["/regions/poissons_ratio"][()] * 0 + 0.5)
    assert any("/regions/poissons_ratio: value 0.5 not below 0.5" in v for v in validate(copy).violations)


def test_group_attributes_are_checksummed_and_range_checked(copy):
    with h5py.File(copy, "r+") as f:
        f["/needle"].attrs["sections"] = 10**7
    _refused(copy, "attribute checksum mismatch")
    with h5py.File(copy, "r+") as f:
        _reseal(f)
    _refused(copy, "/needle: attribute sections: value 1e+07 above the maximum 1000")
    with h5py.File(copy, "r+") as f:
        f["/needle"].attrs["sections"] = 40
        f["/needle"].attrs["length"] = np.nan
        _reseal(f)
    _refused(copy, "/needle: attribute length is NaN/inf")


def test_an_oversized_attribute_is_refused_without_reading_it(copy):
    with h5py.File(copy, "r+") as f:
        attrs = dict(f["/needle"].attrs)
        del f["/needle"]
        g = f.create_group("/needle", track_order=True)  # a new-style header: dense attribute storage
        g.attrs.update(attrs)
        g.attrs["note"] = np.bytes_(b"x" * (4 * tol.bundle_max_attribute_bytes))
    _refused(copy, f"/needle: attribute note holds {4 * tol.bundle_max_attribute_bytes} bytes")


def test_a_huge_declared_shape_is_a_listed_violation_not_a_memory_error(copy):
    with h5py.File(copy, "r+") as f:
        del f["/regions/friction_per_mm"]
        f.create_dataset("/regions/friction_per_mm", shape=(4, 10**10), dtype=np.float64, chunks=(1, 1024))
        f.create_dataset("/provenance/huge", shape=(2 * 10**10,), dtype=np.float64)  # contiguous, unallocated
    res = validate(copy)
    assert any(v.startswith("/regions/friction_per_mm: declares 320000000000 bytes") for v in res.violations)
    assert any(v.startswith("/provenance/huge: declares 160000000000 bytes but stores 0") for v in res.violations)
    assert main(["validate", str(copy)]) == 2


def test_deep_nesting_is_bounded(copy):
    with h5py.File(copy, "r+") as f:
        g = f.require_group("/provenance")
        for i in range(3000):
            g = g.create_group(f"g{i}")
    t0 = time.perf_counter()
    res = validate(copy)
    assert time.perf_counter() - t0 < 20  # was 71 s; a bound, not a benchmark: the walk stops at the limit
    assert any(f"groups nested deeper than {tol.bundle_max_depth} levels" in v for v in res.violations)


def test_many_unknown_objects_are_bounded(copy):
    with h5py.File(copy, "r+") as f:
        g = f.require_group("/future")
        for i in range(tol.bundle_max_objects + 10):
            g.create_group(f"g{i}")
    res = validate(copy)
    assert any(f"more than {tol.bundle_max_objects} objects" in v for v in res.violations)


def test_the_intact_sample_opens_and_its_checks_pass(sample_bundle):
    with open_bundle(sample_bundle) as b:
        assert b.dataset("/fem/kinv/block").shape[0] == 3 * len(b.points)
        assert len(b.read("/regions/names")) == 4
    assert validate(sample_bundle).ok


def test_a_1_3_bundle_without_the_attribute_checksum_is_read_a_1_4_one_is_refused(copy):
    with h5py.File(copy, "r+") as f:
        del f.attrs[ATTRIBUTES_DIGEST]
    with pytest.raises(BundleFormatError, match="root attribute attributes_sha256 is missing"):
        open_bundle(copy)
    with h5py.File(copy, "r+") as f:
        f.attrs["format_version"] = "1.3.0"  # written before the checksum existed: bounds still hold it
    with open_bundle(copy) as b:
        assert b.format_version == "1.3.0" and len(b.points) > 0
    assert validate(copy).ok
