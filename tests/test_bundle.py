"""Stage bundle + brachyprep validate: layout, round trip, VTK readers, corruption, PHI, atomicity."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from helpers import SLOW_BUNDLE_WRITER

from brachyprep.cli.main import main
from brachyprep.pipeline.engine.build import build
from brachyprep.runtime.bundle import BUNDLE_FILE_NAME, layout, open_bundle, sha256_of, validate
from brachyprep.runtime.bundlecheck import ATTRIBUTES_DIGEST, attributes_digest
from brachyprep.runtime.errors import BundleFormatError
from brachyprep.samples.generate import sample_dir


@pytest.fixture(scope="module")
def built(sample_build):
    return sample_build


@pytest.fixture()
def copy(built, tmp_path):
    dst = tmp_path / BUNDLE_FILE_NAME
    shutil.copy(built.outdir / BUNDLE_FILE_NAME, dst)
    return dst


def test_round_trip_matches_the_stage_artifacts(built):
    a = built.artifacts
    m, k, t, cs = a["renumber"], a["kinv"], a["tag"], a["extract"]
    with open_bundle(built.outdir / BUNDLE_FILE_NAME) as b:
        assert b.attrs()["format"] == "brachyprep-bundle" and b.format_version == "3.0.0"
        assert np.array_equal(b.points, m.points) and np.array_equal(b.tets, m.tets)
        assert np.array_equal(b.region, m.region) and b.region_names == list(m.region_names)
        assert np.array_equal(np.nonzero(b.read("/VTKHDF/PointData/fixed"))[0], np.sort(m.fixed))
        assert abs(b.K() - k.K).max() == 0
        assert np.array_equal(b.dataset("/fem/kinv/block")[:], k.block) and np.array_equal(
            b.read("/fem/kinv/nodes"), k.nodes
        )
        ka = b.attrs("/fem/kinv")
        assert (
            ka["mode"] == "needle"
            and ka["dtype"] == "float64"
            and ka["residual"] == pytest.approx(k.checks["residual"])
        )
        assert np.array_equal(b.read("/tags/element"), t.element) and b.read("/tags/element").dtype == np.int16
        assert "/tags/weights" not in b  # derived at load (bundle.tag_weights = "derived")
        assert np.array_equal(b.read("/images/pixels"), cs.images.pixels)
        assert np.array_equal(b.read("/frames/patient_from_scene"), cs.patient_from_scene)
        # materials per region from the scene (prostate: E 0.06 MPa, nu 0.49)
        i = b.region_names.index("prostate")
        assert b.read("/regions/youngs_modulus")[i] == 0.06 and b.read("/regions/poissons_ratio")[i] == 0.49
        assert "D4" in list(b.read("/template/hole_names")) and len(b.read("/template/holes_over_target")) > 10
        assert b.json("/quality/report_json")["overall"]["tets"] == len(m.tets)
        prov = b.json("/provenance/record_json")
        assert prov["scene"]["sha256"] == b.attrs()["scene_sha256"] and set(prov["stages"]) >= {
            "extract",
            "kinv",
            "tag",
        }
        assert all(set(e) == {"sha256", "size"} for e in prov["inputs"])  # no paths
        # the culled contours rebuild the cull stage's loops
        st = a["tile"].contours.structure("prostate")
        loops = b.read("/contours/prostate/loops")
        assert len(loops) == sum(len(p.loops) for p in st.planes)
        assert np.array_equal(b.read("/contours/prostate/points")[: loops[0, 2]], st.planes[0].loops[0].points)


def test_the_writer_writes_only_what_the_layout_describes_and_everything_validates(built):
    res = validate(built.outdir / BUNDLE_FILE_NAME)
    assert res.ok, res.violations
    assert res.unknown == []
    s = res.summary
    m = built.artifacts["renumber"]
    assert (s["n"], s["k"], s["c"], s["s"], s["R"], s["C"]) == (
        len(m.points),
        len(m.tets),
        len(built.artifacts["kinv"].nodes),
        12,
        480,
        640,
    )
    # every required entry of the layout is present, and every dataset carries a checksum
    with h5py.File(built.outdir / BUNDLE_FILE_NAME, "r") as f:
        for e in layout()["entries"]:
            if "{" not in e["path"] and e.get("required", True):
                assert e["path"] in f, e["path"]
        f.visititems(
            lambda name, o: isinstance(o, h5py.Dataset) and (len(o.attrs.get("sha256", "")) == 64 or pytest.fail(name))
        )
        assert f["/fem/kinv/block"].fletcher32 and f["/tags/element"].compression == "gzip"


def test_the_writer_refuses_a_dataset_the_layout_does_not_describe(tmp_path):
    from brachyprep.pipeline.stages.bundle import _Writer
    from brachyprep.runtime.errors import InternalError

    with h5py.File(tmp_path / "x.h5", "w") as f:
        w = _Writer(f, "none")
        w.put("/VTKHDF/Points", np.zeros((5, 3)))
        with pytest.raises(InternalError, match="not described"):
            w.put("/fem/extra", np.zeros(3))
        with pytest.raises(InternalError, match="dtype"):
            w.put("/VTKHDF/Types", np.zeros(4, np.int32))
        with pytest.raises(InternalError, match="n = 5"):
            w.put("/VTKHDF/PointData/fixed", np.zeros(6, np.uint8))


def test_pyvista_and_vtk_hdf_reader_open_the_bundle(built):
    import pyvista as pv
    import vtk

    path = str(built.outdir / BUNDLE_FILE_NAME)
    m = built.artifacts["renumber"]
    g = pv.read(path)
    assert g.n_cells == len(m.tets) and g.n_points == len(m.points)
    assert set(np.unique(g.celltypes).tolist()) == {10}
    assert np.array_equal(np.asarray(g.cell_data["region"]), m.region)
    r = vtk.vtkHDFReader()
    r.SetFileName(path)
    r.Update()
    o = r.GetOutput()
    assert o.GetNumberOfCells() == len(m.tets) and o.GetCellType(0) == 10
    assert o.GetCellData().GetArray("region").GetRange() == (0.0, float(len(m.region_names) - 1))


def test_k_is_stored_as_its_upper_triangle_and_a_2x_bundle_with_every_entry_reads_the_same_k(built, copy):
    """Format 3.0 stores K's upper triangle (K is symmetric: the kinv stage solves with the mirrored one);
    a 2.x bundle stores every entry and must still read, as the same matrix; a 3.x file with entries below
    the diagonal is refused by the validator."""
    with open_bundle(copy) as b:
        K = b.K()
    assert abs(K - K.T).max() == 0 and abs(K - built.artifacts["kinv"].K).max() == 0
    with h5py.File(copy, "r") as f:
        ip = f["/fem/K/indptr"][()]
        assert np.all(f["/fem/K/indices"][()] >= np.repeat(np.arange(K.shape[0]), np.diff(ip)))
        assert f["/fem/K/data"].shape[0] < 0.52 * K.nnz  # measured 0.508 (the diagonal is stored once)
    full = K.tocsr()
    full.sort_indices()
    arrays = {"data": full.data, "indices": full.indices.astype(np.int64), "indptr": full.indptr.astype(np.int64)}
    for name, arr in arrays.items():
        _rewrite(copy, f"/fem/K/{name}", lambda a, arr=arr: arr)
    res = validate(copy)
    assert any("entries below the diagonal; format 3.x stores the upper triangle only" in v for v in res.violations)
    with h5py.File(copy, "r+") as f:
        f.attrs["format_version"] = "2.0.0"
        f.attrs[ATTRIBUTES_DIGEST] = attributes_digest(f)
    assert validate(copy).ok
    with open_bundle(copy) as b:
        assert b.format_version == "2.0.0" and abs(b.K() - K).max() == 0


def _rewrite(path: Path, ds_path: str, fn) -> None:
    """Change a dataset's values and refresh its checksum (so only the semantic check can catch it)."""
    with h5py.File(path, "r+") as f:
        ds = f[ds_path]
        data = fn(ds[()])
        attrs = dict(ds.attrs)
        del f[ds_path]
        new = f.create_dataset(ds_path, data=data)
        for k, v in attrs.items():
            new.attrs[k] = v
        new.attrs["sha256"] = sha256_of(data)


def _flip_byte(path: Path, ds_path: str, at: int = 100) -> None:
    with h5py.File(path, "r") as f:
        ds = f[ds_path]
        if ds.chunks is None:
            off = ds.id.get_offset()
        else:  # its largest chunk (a compressed chunk of zeros is a few bytes)
            info = max((ds.id.get_chunk_info(i) for i in range(ds.id.get_num_chunks())), key=lambda c: c.size)
            assert info.size > at
            off = info.byte_offset
    with open(path, "r+b") as fh:
        fh.seek(off + at)
        b = fh.read(1)
        fh.seek(off + at)
        fh.write(bytes([b[0] ^ 0xFF]))


@pytest.mark.parametrize(
    "case, expect",
    [
        ("flip-contiguous", "/VTKHDF/Points: checksum mismatch"),
        ("flip-chunked", "/fem/kinv/block: cannot be read"),
        ("drop", "/fem/K/data: required dataset is missing"),
        ("drop-in-optional-group", "/images/slice_z: missing although /images is present"),
        ("major", "major version 4"),
        ("nan", "/fem/kinv/block: 1 NaN/inf values"),
        ("left-handed", "not right-handed"),
        ("index", "/fem/fixed_nodes: index out of range"),
        ("dtype", "/VTKHDF/Types: dtype int32"),
        ("type-attr", "fixed-length ASCII"),
    ],
)
def test_the_validator_catches_each_corruption(copy, case, expect):
    if case == "flip-contiguous":
        _flip_byte(copy, "/VTKHDF/Points")
    elif case == "flip-chunked":
        _flip_byte(copy, "/fem/kinv/block", at=5000)
    elif case == "drop":
        with h5py.File(copy, "r+") as f:
            del f["/fem/K/data"]
    elif case == "drop-in-optional-group":
        with h5py.File(copy, "r+") as f:
            del f["/images/slice_z"]
    elif case == "major":
        with h5py.File(copy, "r+") as f:
            f.attrs["format_version"] = "4.0.0"
    elif case == "nan":
        _rewrite(copy, "/fem/kinv/block", lambda a: np.where(np.arange(a.size).reshape(a.shape) == 7, np.nan, a))
    elif case == "left-handed":
        _rewrite(copy, "/VTKHDF/Connectivity", lambda a: np.concatenate([a[[1, 0, 2, 3]], a[4:]]))
    elif case == "index":
        _rewrite(copy, "/fem/fixed_nodes", lambda a: np.concatenate([[10**6], a[1:]]))
    elif case == "dtype":
        _rewrite(copy, "/VTKHDF/Types", lambda a: a.astype(np.int32))
    elif case == "type-attr":
        with h5py.File(copy, "r+") as f:
            f["/VTKHDF"].attrs["Type"] = "UnstructuredGrid"  # variable-length: VTK 9.3 rejects it
    res = validate(copy)
    assert not res.ok
    assert any(expect in v for v in res.violations), res.violations


def test_validate_cli_exit_codes_and_listing(copy, capsys):
    assert main(["validate", str(copy)]) == 0
    assert "valid brachyprep bundle 3.0.0" in capsys.readouterr().out
    _flip_byte(copy, "/VTKHDF/Points")
    with h5py.File(copy, "r+") as f:
        del f["/regions/names"]
    assert main(["validate", str(copy)]) == 2
    err = capsys.readouterr().err
    assert (
        "3 violation(s)" in err
        and "attribute checksum mismatch" in err
        and "/regions/names: required dataset is missing" in err
        and "/VTKHDF/Points: checksum" in err
    )
    assert main(["validate", str(copy.parent / "missing.vtkhdf")]) == 2


def test_the_runtime_refuses_a_new_major_and_a_corrupt_dataset(copy):
    with open_bundle(copy) as b:
        assert len(b.points) > 0
    _flip_byte(copy, "/VTKHDF/Points")
    with open_bundle(copy) as b, pytest.raises(BundleFormatError, match="fails its checksum"):
        b.points
    with h5py.File(copy, "r+") as f:
        f.attrs["format_version"] = "4.1.0"
    with pytest.raises(BundleFormatError, match="not readable by this brachyprep"):
        open_bundle(copy)
    with h5py.File(copy, "r+") as f:
        f.attrs["format_version"] = "3.7.0"  # a newer minor only adds: still readable
        f.create_dataset("/future/extra", data=np.arange(3))
    with pytest.raises(BundleFormatError, match="attribute checksum mismatch"):
        open_bundle(copy)  # changed after writing: the attributes' checksum no longer matches
    with h5py.File(copy, "r+") as f:
        f.attrs[ATTRIBUTES_DIGEST] = attributes_digest(f)  # what a newer writer would have written
    with open_bundle(copy) as b:
        assert b.format_version == "3.7.0"
    assert validate(copy).unknown == ["/future", "/future/extra"]


def test_no_patient_identity_in_the_bundle(tmp_path):
    import pydicom

    src = tmp_path / "DOEHOFFMANN_JANEQ_MRN4711XYZ"  # patient dirs are often named after the patient
    shutil.copytree(sample_dir(), src)
    uids, others = set(), set()
    for p in src.glob("*.dcm"):
        ds = pydicom.dcmread(p)
        ds.PatientName = "DOEHOFFMANN^JANEQ"
        ds.PatientID = "MRN4711XYZ"
        ds.PatientBirthDate = "19591231"
        ds.InstitutionName = "ST ELSEWHERE HOSPITAL"
        uids.add(str(ds.StudyInstanceUID))
        others.update(str(ds.get(k, "")) for k in ("SeriesInstanceUID", "SOPInstanceUID", "FrameOfReferenceUID"))
        ds.save_as(p)
    r = build(src, outdir=tmp_path / "out")
    path = r.outdir / BUNDLE_FILE_NAME
    raw = path.read_bytes()
    texts = [raw]
    with h5py.File(path, "r") as f:  # compressed datasets and attributes, decoded

        def grab(name, o):
            for v in o.attrs.values():
                texts.append(str(v).encode())
            if isinstance(o, h5py.Dataset) and o.dtype.kind in "OS":
                texts.append(str(o[()]).encode())

        f.visititems(grab)
        texts.extend(str(v).encode() for v in f.attrs.values())
        study = f.attrs["study_hash"]
    blob = b"\n".join(texts)
    # long strings only: 3-byte ones occur by chance in 100 MB of compressed data
    for secret in [b"DOEHOFFMANN", b"JANEQ", b"MRN4711XYZ", b"19591231", b"ST ELSEWHERE", *(u.encode() for u in uids)]:
        assert secret not in blob, secret
    from brachyprep.pipeline.geometry.contours import uid_digest
    from brachyprep.pipeline.stages.bundle import study_hash

    assert len(study) == 64 and study == study_hash(uid_digest(u) for u in uids)[0]
    # nor outside it: build.json and the cache entries hold no folder path (named after the patient) nor UID
    written = [r.build_json, *sorted((r.outdir / ".cache").rglob("*.art"))]
    for p in written:
        data = p.read_bytes()
        for secret in [b"DOEHOFFMANN", b"MRN4711XYZ", *(u.encode() for u in uids | others if u)]:
            assert secret not in data, (p.name, secret)
    record = json.loads(r.build_json.read_text())
    assert len(record["patient_dir_hash"]) == 64 and "<PATIENT_DIR>/scene.toml" == record["scene"]["source"]


def test_an_interrupted_write_leaves_the_previous_bundle_and_no_partial_file(built, tmp_path):
    from brachyprep.pipeline.stages import bundle as bundle_mod

    a = built.artifacts
    target = tmp_path / BUNDLE_FILE_NAME
    shutil.copy(built.outdir / BUNDLE_FILE_NAME, target)
    before = target.read_bytes()

    def boom(path):
        if path == "/fem/kinv/block":
            raise KeyboardInterrupt  # e.g. Ctrl-C halfway through

    with pytest.raises(KeyboardInterrupt):
        bundle_mod.write_bundle(
            target,
            **bundle_mod.artifact_inputs(a),
            scene=_scene(),
            scene_sha256="x",
            provenance={},
            progress=boom,
        )
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [BUNDLE_FILE_NAME]


def _scene():
    from brachyprep.pipeline.engine.scene import load_scene

    return load_scene(sample_dir() / "scene.toml").data


@pytest.mark.slow
def test_a_killed_build_keeps_the_old_bundle_and_the_next_build_cleans_up(built, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(built.outdir, out)
    before = (out / BUNDLE_FILE_NAME).read_bytes()
    proc = subprocess.Popen(
        [sys.executable, "-c", SLOW_BUNDLE_WRITER, "build", str(sample_dir()), "-o", str(out), "--force", "-q"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "WRITING"
        tmps = list(out.glob(f".{BUNDLE_FILE_NAME}.*.tmp"))
        assert len(tmps) == 1
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert (out / BUNDLE_FILE_NAME).read_bytes() == before and validate(out / BUNDLE_FILE_NAME).ok
    r = build(sample_dir(), outdir=out)  # the killed run re-saved upstream stages, so the bundle is rewritten
    assert list(out.glob(f".{BUNDLE_FILE_NAME}.*.tmp")) == [] and validate(out / BUNDLE_FILE_NAME).ok
    r = build(sample_dir(), outdir=out)
    assert r.records["bundle"].status == "cached"  # the file on disk is the current one
    (out / BUNDLE_FILE_NAME).unlink()
    r = build(sample_dir(), outdir=out)
    assert r.records["bundle"].status == "ran" and r.records["kinv"].status == "cached"
    assert validate(out / BUNDLE_FILE_NAME).ok


def test_compliance_reads_rows_lazily_and_k_inverse_is_reciprocal(built):
    k = built.artifacts["kinv"]
    a, b = k.nodes[[3, 50, 120]], k.nodes[[7, 90]]
    with open_bundle(built.outdir / BUNDLE_FILE_NAME) as bd:
        Cab, Cba = bd.compliance(a, b), bd.compliance(b, a)
        assert Cab.shape == (9, 6)
        # reciprocity (Maxwell-Betti): K^-1 is symmetric, to the solver's residual
        assert np.abs(Cab - Cba.T).max() < 1e-9 * np.abs(Cab).max()
        # zero load, zero displacement; a load moves its own node along it (positive compliance)
        assert np.array_equal(bd.compliance(np.arange(10), b) @ np.zeros(6), np.zeros(30))
        Cbb = bd.compliance(b, b)
        assert np.all(np.diag(Cbb) > 0)
        assert "/fem/kinv/block" not in bd._cache  # the block itself was never read whole
        with pytest.raises(BundleFormatError, match="not stored"):
            bd.compliance(a, [int(np.setdiff1d(np.arange(len(built.artifacts["renumber"].points)), k.nodes)[0])])


def test_report_regenerates_from_the_bundle(copy, capsys):
    assert main(["report", str(copy)]) == 0
    data = json.loads((copy.parent / "quality.json").read_text())
    assert data["overall"]["tets"] == validate(copy).summary["k"]
    assert (copy.parent / "quality.html").stat().st_size > 10_000


def test_the_free_space_estimate_bounds_the_bundle_and_counts_weights_only_when_stored(built):
    """bundle.estimated_bytes: above the written file; the tag weights (4 float64 a voxel) only if stored."""
    from brachyprep.pipeline.stages import bundle as bundle_mod

    a = built.artifacts
    args = (a["renumber"], a["kinv"], a["tag"], a["extract"])
    derived = bundle_mod.estimated_bytes(*args)
    stored = bundle_mod.estimated_bytes(*args, stored_weights=True)
    assert derived >= (built.outdir / BUNDLE_FILE_NAME).stat().st_size
    assert stored - derived == 32 * a["tag"].element.size
    assert derived < 0.5 * stored  # the sample's weights are most of an estimate that counts them
