"""Stage ``bundle``: the versioned HDF5 bundle (``bundle.vtkhdf``) the runtime loads.

Layout: ``schemas/bundle.schema.json`` (see :mod:`brachyprep.runtime.bundle`).
Every dataset written goes through :meth:`_Writer.put`, which refuses a path,
dtype or shape the layout does not describe, so the file and the schema cannot
drift apart.  ``/VTKHDF`` is a VTKHDF 2.2 UnstructuredGrid, so ParaView,
``pyvista.read`` and ``vtkHDFReader`` open the bundle directly.

Atomic: the file is written as ``.bundle.vtkhdf.<pid>.tmp`` in the output
folder and renamed over the old bundle only when complete and closed; on any
error the temporary file is removed and the previous bundle is untouched.
Stale temporaries of killed builds are removed by the next build.

No patient identity: nothing is copied from the DICOM headers except geometry
and pixels.  The study is identified by HMAC-SHA256 of its StudyInstanceUIDs
with the salt in the environment variable ``BRACHYPREP_SALT`` (a site secret),
else a built-in salt (links builds of one study; not secret).  Paths of input
files are not stored, only their sha256 and size.  (Ultrasound pixels can carry
burned-in text; brachyprep does not scrub pixels.)
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from brachyprep.pipeline.engine.dag import register_stage
from brachyprep.pipeline.engine.fsutil import check_free_space, output_error, remove_stale_temporaries, sha256_file
from brachyprep.pipeline.engine.privacy import SALT_ENV, site_hmac
from brachyprep.pipeline.engine.scene import Scene, canonical_json
from brachyprep.pipeline.geometry.contours import ContourSet
from brachyprep.pipeline.stages.kinv import KinvResult
from brachyprep.pipeline.stages.renumber import TetMesh
from brachyprep.pipeline.stages.report import QualityReport
from brachyprep.pipeline.stages.tag import VoxelTags, tag_weights, tagged_images
from brachyprep.pipeline.stages.template import TemplatePlacement
from brachyprep.pipeline.stages.tile import SurfaceSet
from brachyprep.runtime import fem
from brachyprep.runtime.bundle import BUNDLE_FILE_NAME, FORMAT, FORMAT_VERSION, Dims, dtype_ok, match_entry, sha256_of
from brachyprep.runtime.bundlecheck import ATTRIBUTES_DIGEST, attributes_digest
from brachyprep.runtime.errors import InternalError
from brachyprep.runtime.tolerances import tol

__all__ = ["BundleConfig", "BundleInfo", "bundle", "configure", "write_bundle", "study_hash", "SALT_ENV"]

log = logging.getLogger(__name__)

#: Environment variable holding the site's secret salt for the study hash.


@dataclass(frozen=True)
class BundleConfig:
    scene: dict
    scene_sha256: str
    compression: str = "gzip"
    salt_id: str = "default"  # "default" or the sha256 of the site salt (so a new salt rebuilds)


def configure(scene: Scene) -> BundleConfig:
    salt = os.environ.get(SALT_ENV)
    return BundleConfig(
        scene=scene.data,
        scene_sha256=scene.digest,
        compression=str(scene.get("bundle.compression")),
        salt_id=hashlib.sha256(salt.encode()).hexdigest() if salt else "default",
    )


@dataclass(frozen=True)
class BundleInfo:
    """What the bundle stage wrote: file name (in the output folder), size, timings, checks."""

    file: str
    key: str
    size_bytes: int
    write_seconds: float
    datasets: int
    sizes_mb: dict
    warnings: tuple[str, ...] = ()
    sha256: str = ""  # of the whole file, so a cached bundle is reused only while its bytes are unchanged

    def summary(self) -> dict:
        return {
            "file": self.file,
            "size_mb": self.size_bytes / 2**20,
            "write_seconds": self.write_seconds,
            "datasets": self.datasets,
            "sizes_mb": self.sizes_mb,
        }


def study_hash(uids, salt: bytes | None = None) -> tuple[str, str]:
    """(hex HMAC-SHA256 of the sorted UIDs (as `uid_digest` gives them), 'site' or 'default'); ('', mode)
    without UIDs."""
    uids = sorted(set(str(u) for u in uids if u))
    digest, mode = site_hmac("\n".join(uids).encode(), salt)
    return (digest if uids else ""), mode


class _Writer:
    """Writes datasets and groups that the layout describes, with checksums, chunking and filters."""

    def __init__(self, f, compression: str, progress: Callable[[str], None] | None = None):
        self.f = f
        self.compression = compression
        self.progress = progress
        self.dims = Dims()
        self.count = 0

    def group(self, path: str, **attrs) -> None:
        entry, _ = match_entry(path)
        if entry is None or entry["kind"] != "group":
            raise InternalError(f"bundle writer: group {path} is not described by schemas/bundle.schema.json")
        g = self.f.require_group(path)
        for name, value in attrs.items():
            if name not in entry.get("attributes", {}):
                raise InternalError(f"bundle writer: attribute {path}:{name} is not described by the layout")
            g.attrs[name] = value

    def put(self, path: str, data, **attrs) -> None:
        import h5py

        entry, _ = match_entry(path)
        if entry is None or entry["kind"] != "dataset":
            raise InternalError(f"bundle writer: dataset {path} is not described by schemas/bundle.schema.json")
        is_str = entry["dtype"] in ("string", "ascii")
        if is_str:
            arr = np.array(data, dtype=object)
            check = np.asarray(data, dtype=str)
        else:
            arr = np.ascontiguousarray(data)
            check = arr
            if not dtype_ok(entry["dtype"], arr.dtype):
                raise InternalError(f"bundle writer: {path} has dtype {arr.dtype}, the layout says {entry['dtype']}")
        msg = self.dims.check(entry["shape"], np.shape(check), local={} if "{" in entry["path"] else None)
        if msg:
            raise InternalError(f"bundle writer: {path}: {msg}")
        kw: dict = {}
        if is_str:
            kw["dtype"] = h5py.string_dtype("utf-8")
        elif arr.ndim >= 1 and arr.nbytes >= tol.bundle_chunk_min_bytes:
            kw["chunks"] = _chunks(path, arr, self.compression == "gzip")
            kw["fletcher32"] = True
            if self.compression == "gzip":  # K^-1: a node's rows a chunk, a fast level (tol)
                level = tol.bundle_kinv_gzip_level if path == "/fem/kinv/block" else tol.bundle_gzip_level
                kw.update(compression="gzip", compression_opts=level, shuffle=True)
        ds = self.f.create_dataset(path, data=arr, **kw)
        ds.attrs["sha256"] = sha256_of(check)
        for name, value in attrs.items():
            ds.attrs[name] = value
        self.count += 1
        if self.progress is not None:
            self.progress(path)


def _chunks(path: str, arr: np.ndarray, compressed: bool) -> tuple[int, ...] | bool:
    budget = tol.bundle_chunk_bytes
    if path == "/fem/kinv/block":  # whole rows of a few nodes: the simulator reads a node's rows
        rows = max(3, min(arr.shape[0], (budget // max(1, arr.shape[1] * arr.itemsize)) // 3 * 3))
        if compressed:  # a chunk is decompressed whole to read any row of it
            rows = min(rows, 3 * tol.bundle_kinv_chunk_nodes)
        return (rows, arr.shape[1])
    if path.startswith("/tags/") or path == "/images/pixels":  # bands of rows of one slice
        row_bytes = int(np.prod(arr.shape[2:])) * arr.itemsize
        return (1, max(1, min(arr.shape[1], budget // max(1, row_bytes))), *arr.shape[2:])
    return True


def _materials(scene: dict, m: TetMesh) -> dict[str, np.ndarray]:
    mats = scene["materials"]
    keys = ("youngs_modulus", "poissons_ratio", "friction_per_mm", "puncture_force")
    return {k: np.array([float(mats[name][k]) for name in m.region_materials]) for k in keys}


#: write_bundle's artifact arguments -> the stage that makes each
ARTIFACT_INPUTS = {
    "mesh": "renumber",
    "contours": "extract",
    "surfaces": "tile",
    "kinv": "kinv",
    "tags": "tag",
    "quality": "report",
    "placement": "template",
}


def artifact_inputs(artifacts: dict) -> dict:
    """write_bundle's artifact keyword arguments from a build's artifacts (``BuildResult.artifacts``)."""
    return {arg: artifacts[stage] for arg, stage in ARTIFACT_INPUTS.items()}


def write_bundle(
    path: Path,
    *,
    mesh: TetMesh,
    contours: ContourSet,
    surfaces: SurfaceSet,
    kinv: KinvResult,
    tags: VoxelTags,
    quality: QualityReport,
    placement: TemplatePlacement,
    scene: dict,
    scene_sha256: str,
    provenance: dict,
    build_key: str = "",
    compression: str = "gzip",
    progress: Callable[[str], None] | None = None,
) -> tuple[int, dict]:
    """Write the bundle atomically to ``path``; returns (datasets written, MB per top-level group)."""
    import h5py

    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    m = mesh
    n, k = len(m.points), len(m.tets)
    try:
        with h5py.File(tmp, "w") as f:  # default libver: VTK bundles HDF5 1.14, which cannot read newer layouts
            w = _Writer(f, compression, progress)
            f.attrs["format"] = FORMAT
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["created_by"] = provenance.get("brachyprep", "")
            shash, smode = study_hash(contours.study_uids)
            f.attrs["study_hash"] = shash
            f.attrs["study_hash_salt"] = smode
            f.attrs["scene_sha256"] = scene_sha256
            f.attrs["build_key"] = build_key
            # /VTKHDF: ParaView / pyvista / vtkHDFReader
            w.group("/VTKHDF", Type=np.bytes_("UnstructuredGrid"), Version=np.array([2, 2], dtype=np.int64))
            w.put("/VTKHDF/Points", np.asarray(m.points, np.float64))
            w.put("/VTKHDF/Connectivity", np.asarray(m.tets, np.int64).reshape(-1))
            w.put("/VTKHDF/Offsets", 4 * np.arange(k + 1, dtype=np.int64))
            w.put("/VTKHDF/Types", np.full(k, 10, np.uint8))
            w.put("/VTKHDF/NumberOfPoints", np.array([n], np.int64))
            w.put("/VTKHDF/NumberOfCells", np.array([k], np.int64))
            w.put("/VTKHDF/NumberOfConnectivityIds", np.array([4 * k], np.int64))
            w.group("/VTKHDF/CellData")
            w.put("/VTKHDF/CellData/region", np.asarray(m.region, np.int32))
            w.group("/VTKHDF/PointData")
            fixed = np.zeros(n, np.uint8)
            fixed[m.fixed] = 1
            w.put("/VTKHDF/PointData/fixed", fixed)
            # regions and materials
            w.group("/regions")
            w.put("/regions/names", list(m.region_names))
            w.put("/regions/material", list(m.region_materials))
            for key, values in _materials(scene, m).items():
                w.put(f"/regions/{key}", values)
            # mesh helpers
            w.group("/mesh")
            indptr, around = m.node_elements
            w.put("/mesh/node_elements/indptr", np.asarray(indptr, np.int64))
            w.put("/mesh/node_elements/indices", np.asarray(around, np.int64))
            w.put("/mesh/box", np.asarray(m.box, np.float64))
            for name, tris in m.interfaces:
                w.put(f"/mesh/interfaces/{name}", np.asarray(tris, np.int64))
            # FEM
            w.group("/fem", element=kinv.element)
            K = fem.upper_triangle(kinv.K)  # format 3.0: K is symmetric, its upper half is stored
            w.group("/fem/K", shape=np.array(K.shape, np.int64), units="N/mm")
            w.put("/fem/K/data", K.data.astype(np.float64))
            w.put("/fem/K/indices", K.indices.astype(np.int64))
            w.put("/fem/K/indptr", K.indptr.astype(np.int64))
            w.put("/fem/fixed_nodes", np.asarray(kinv.fixed, np.int64))
            if kinv.tets10 is not None:
                w.put("/fem/tets10", np.asarray(kinv.tets10, np.int64))
            c = kinv.checks
            kattrs = dict(
                mode=kinv.mode,
                dtype=str(kinv.block.dtype),
                method=str(c.get("method", "")),
                residual=float(c["residual"]),
                symmetry_error=float(c["symmetry_error"]),
                condition_estimate=float(c["condition_estimate"]),
                positive_definite=bool(c["positive_definite"]),
            )
            if "float32_relative_error" in c:
                kattrs["float32_relative_error"] = float(c["float32_relative_error"])
            w.group("/fem/kinv", **kattrs)
            w.put("/fem/kinv/block", kinv.block)
            w.put("/fem/kinv/nodes", np.asarray(kinv.nodes, np.int64))
            # frames
            w.group("/frames")
            w.put("/frames/patient_from_scene", np.asarray(contours.patient_from_scene, np.float64))
            # images and tags
            if contours.images is not None:
                images = tagged_images(contours, tags)  # the slices and pixels the mesh box covers (tag.crop)
                g = images.geometry
                win = {}
                if tags.window is not None:
                    win = dict(
                        window_start=np.array(tags.window.start, np.int64),
                        series_shape=np.array(tags.window.source_shape, np.int64),
                    )
                w.group("/images", modality=g.modality, rescale=np.asarray(images.rescale, np.float64), **win)
                w.put("/images/pixels", np.asarray(images.pixels))
                w.put("/images/slice_z", np.asarray(g.slice_z, np.float64))
                w.put("/images/slice_offset", np.asarray(g.slice_offset, np.float64))
                w.put("/images/pixel_spacing", np.asarray(g.pixel_spacing, np.float64))
                if tags.element.size:
                    w.group("/tags", stride=int(tags.stride), method=str(tags.checks.get("method", "")))
                    w.put("/tags/element", tags.element)  # the smallest integer type that holds the tets
                    if stores_tag_weights(scene):  # else the runtime derives them
                        w.put("/tags/weights", tag_weights(m, contours, tags))
            # template and needle
            grid = placement.grid
            holes = grid.holes()
            w.group(
                "/template",
                spacing=float(grid.spacing),
                center_column=grid.center_column,
                row1_xy=np.asarray(grid.row1_xy, np.float64),
                probe_xy=np.asarray(placement.probe_xy, np.float64),
                planned_holes=int(placement.planned),
            )
            w.put("/template/columns", list(grid.columns))
            w.put("/template/rows", list(grid.rows))
            w.put("/template/hole_names", list(holes))
            w.put("/template/hole_xy", np.array(list(holes.values()), np.float64).reshape(-1, 2))
            w.put("/template/holes_over_target", list(placement.target_holes))
            nd = scene["needle"]
            w.group(
                "/needle",
                gauge=int(nd["gauge"]),
                length=float(nd["length"]),
                youngs_modulus=float(nd["youngs_modulus"]),
                poissons_ratio=float(nd["poissons_ratio"]),
                sections=int(nd["sections"]),
            )
            # surfaces and culled contours
            w.group("/surfaces")
            for s in surfaces.surfaces:
                w.put(f"/surfaces/{s.name}/vertices", np.asarray(s.vertices, np.float64))
                w.put(f"/surfaces/{s.name}/faces", np.asarray(s.faces, np.int64))
            w.group("/contours")
            for st in surfaces.contours.structures:
                if not st.planes:
                    continue
                pts, loops, start = [], [], 0
                for pi, pl in enumerate(st.planes):
                    for lp in pl.loops:
                        pts.append(lp.points)
                        loops.append([pi, start, len(lp.points), int(lp.hole)])
                        start += len(lp.points)
                w.put(f"/contours/{st.name}/points", np.concatenate(pts).astype(np.float64))
                w.put(f"/contours/{st.name}/loops", np.array(loops, np.int64))
                w.put(f"/contours/{st.name}/plane_z", st.z.astype(np.float64))
            # quality and provenance
            w.group("/quality")
            w.put("/quality/report_json", json.dumps(quality.data, sort_keys=True, default=float))
            w.group("/provenance")
            w.put("/provenance/record_json", json.dumps(provenance, sort_keys=True, default=str))
            count = w.count
            f.attrs[ATTRIBUTES_DIGEST] = attributes_digest(f)  # last: it covers every other attribute
            sizes = {}
            for name, obj in f.items():
                tot = 0

                def add(_, o):
                    nonlocal tot
                    if isinstance(o, h5py.Dataset):
                        tot += o.id.get_storage_size()

                if isinstance(obj, h5py.Group):
                    obj.visititems(add)
                sizes[name] = tot / 2**20
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return count, sizes


def _remove_stale(outdir: Path) -> None:
    """Temporary bundles that killed builds left (``.bundle.vtkhdf.<pid>.tmp`` whose process is gone)."""
    remove_stale_temporaries(outdir, f".{BUNDLE_FILE_NAME}.*.tmp")


def stores_tag_weights(scene: dict) -> bool:
    """The scene asks for the tags' weights in the bundle (``bundle.tag_weights = "stored"``; by default
    the runtime derives them)."""
    return scene.get("bundle", {}).get("tag_weights") == "stored"


def estimated_bytes(
    mesh: TetMesh, kinv: KinvResult, tags: VoxelTags, contours: ContourSet, stored_weights: bool = False
) -> int:
    """An upper bound on the bundle's size (bytes): its arrays uncompressed (gzip makes the file smaller),
    with the tags' four weights a voxel only when ``stored_weights`` (``bundle.tag_weights = "stored"``)."""
    arrays = [mesh.points, mesh.tets, kinv.block, kinv.K.data, kinv.K.indices, kinv.K.indptr, tags.element]
    if kinv.tets10 is not None:
        arrays.append(kinv.tets10)
    if contours.images is not None:
        arrays.append(contours.images.pixels)
    total = sum(np.asarray(a).size * 8 for a in arrays)  # written as 8-byte values at most
    total += 4 * 8 * tags.element.size if stored_weights else 0
    return int(total + 4 * len(mesh.tets) * 8 + (1 << 20))  # + node-element map, + strings and headers


def intact(info: BundleInfo, outdir) -> bool:
    """The bundle a cached BundleInfo describes is still in ``outdir``, unchanged: same size and SHA-256 of the
    whole file (0.12 s for the sample's 115 MB; the hash covers the build key stored in it), so a bundle whose
    K^-1 chunks were altered in place is written again, not served."""
    p = Path(outdir) / info.file
    try:
        return bool(info.sha256) and p.stat().st_size == info.size_bytes and sha256_file(p) == info.sha256
    except OSError:
        return False


def provenance_record(ctx) -> dict:
    """Versions, scene, input file hashes (no paths), stage keys and timings, machine."""
    return {
        "brachyprep": ctx.versions.get("brachyprep", ""),
        "versions": ctx.versions,
        "scene": {"sha256": ctx.scene.digest, "config": ctx.scene.data},
        "inputs": sorted(({"sha256": e["sha256"], "size": e["size"]} for e in ctx.manifest), key=lambda e: e["sha256"]),
        "inputs_sha256": hashlib.sha256(canonical_json(sorted(e["sha256"] for e in ctx.manifest)).encode()).hexdigest(),
        "stages": {n: {k: r.get(k) for k in ("status", "seconds", "key", "digest")} for n, r in ctx.stages.items()},
        "machine": {"platform": platform.platform(), "processor": platform.machine(), "cpus": os.cpu_count()},
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


@register_stage(
    "bundle",
    inputs=("extract", "tile", "renumber", "kinv", "tag", "report", "template"),
    configure=configure,
    version="4",
    sink=True,
    intact=intact,
)
def bundle(
    contours: ContourSet,
    surfaces: SurfaceSet,
    m: TetMesh,
    kinv: KinvResult,
    tags: VoxelTags,
    quality: QualityReport,
    placement: TemplatePlacement,
    cfg: BundleConfig,
    *,
    ctx,
) -> BundleInfo:
    """Versioned HDF5 bundle (VTKHDF mesh + FEM + tags + images), written atomically."""
    t0 = time.perf_counter()
    out = Path(ctx.outdir) / BUNDLE_FILE_NAME
    _remove_stale(ctx.outdir)
    stored = stores_tag_weights(cfg.scene)
    check_free_space(ctx.outdir, estimated_bytes(m, kinv, tags, contours, stored_weights=stored), "bundle")
    try:
        count, sizes = write_bundle(
            out,
            mesh=m,
            contours=contours,
            surfaces=surfaces,
            kinv=kinv,
            tags=tags,
            quality=quality,
            placement=placement,
            scene=cfg.scene,
            scene_sha256=cfg.scene_sha256,
            provenance=provenance_record(ctx),
            build_key=ctx.key,
            compression=cfg.compression,
        )
    except OSError as exc:
        raise output_error(exc, ctx.outdir, "bundle") from None
    seconds = time.perf_counter() - t0
    size = out.stat().st_size
    digest = sha256_file(out)
    log.info("bundle: %s, %.1f MB, %d datasets, %.2f s", out.name, size / 2**20, count, seconds)
    return BundleInfo(
        file=out.name,
        key=ctx.key,
        size_bytes=size,
        write_seconds=seconds,
        datasets=count,
        sizes_mb=sizes,
        sha256=digest,
    )
