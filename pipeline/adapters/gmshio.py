"""gmsh adapter: a context-managed session, surface remeshing and conforming multi-region meshing.

Takes and returns plain arrays (points (n, 3) float64 mm; triangles (m, 3) and
tetrahedra (k, 4) int64, 0-based).  gmsh is process-global state, so sessions
are serialised by a lock and always finalised.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from brachyprep.pipeline.engine.fsutil import exit_with_parent
from brachyprep.runtime.errors import MeshingError

__all__ = [
    "session",
    "keep_signal_dispositions",
    "remesh_surface",
    "Grading",
    "box_surface",
    "VolumeSpec",
    "Corridor",
    "mesh_regions",
    "mesh_regions_isolated",
    "write_msh",
    "element_qualities",
    "ALGORITHMS_3D",
]

_LOCK = threading.Lock()

#: Scene names of gmsh's 3D algorithms (Mesh.Algorithm3D).
ALGORITHMS_3D = {"delaunay": 1, "frontal": 4, "hxt": 10}


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Send C-level stdout to a temporary file (Netgen's optimiser prints there), then log it at debug.

    Without this, ``brachyprep build --json`` would have mesher chatter in its JSON.
    """
    import logging
    import os
    import sys
    import tempfile

    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # stdout replaced (e.g. captured): nothing to guard
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile(mode="w+b") as sink:
        os.dup2(sink.fileno(), fd)
        try:
            yield
        finally:
            sys.stdout.flush()
            os.dup2(saved, fd)
            os.close(saved)
            sink.seek(0)
            text = sink.read().decode(errors="replace").strip()
            if text:
                logging.getLogger(__name__).debug("mesher output: %s", text[:2000])


#: Signals whose process-wide disposition ``gmsh.initialize`` resets to the default, restored after it.
#: SIGPIPE: Python ignores it (a write to a closed pipe raises BrokenPipeError); at the default it kills
#: the process, as the process pool's pipe to a child that gmsh had crashed did (exit -13).  SIGINT:
#: Python's handler raises KeyboardInterrupt, so a Ctrl-C unwinds and removes the temporary files.
_GMSH_RESET_SIGNALS = ("SIGPIPE", "SIGINT")


@contextlib.contextmanager
def keep_signal_dispositions() -> Iterator[None]:
    """Save the C-level dispositions of :data:`_GMSH_RESET_SIGNALS` and put them back afterwards, from any
    thread (``sigaction`` through ctypes: :func:`signal.signal` works only in the main thread, and Python's
    own record of a handler does not see a library's change).  A no-op where libc has no ``sigaction``."""
    import ctypes
    import ctypes.util
    import signal

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        sigaction = libc.sigaction
    except (OSError, AttributeError):
        yield
        return
    # struct sigaction is opaque here: 512 bytes hold it on every POSIX libc (152 on glibc x86-64).
    saved = {}
    for name in _GMSH_RESET_SIGNALS:
        num = getattr(signal, name, None)
        if num is not None:
            buf = ctypes.create_string_buffer(512)
            if sigaction(int(num), None, buf) == 0:
                saved[int(num)] = buf
    try:
        yield
    finally:
        for num, buf in saved.items():
            sigaction(num, buf, None)


@contextlib.contextmanager
def session(name: str = "brachyprep", threads: int = 1) -> Iterator[object]:
    import gmsh

    with _LOCK, _quiet_stdout():
        with keep_signal_dispositions():
            gmsh.initialize(interruptible=False)
        try:
            gmsh.option.setNumber("General.Terminal", 0)
            gmsh.option.setNumber("General.NumThreads", threads)
            gmsh.model.add(name)
            yield gmsh
        finally:
            gmsh.finalize()


def _add_discrete_surface(gmsh, vertices: np.ndarray, faces: np.ndarray) -> int:
    tag = gmsh.model.addDiscreteEntity(2)
    start = int(gmsh.model.mesh.getMaxNodeTag()) + 1
    ntags = np.arange(start, start + len(vertices), dtype=np.int64)
    gmsh.model.mesh.addNodes(2, tag, ntags, np.asarray(vertices, float).ravel())
    e0 = int(gmsh.model.mesh.getMaxElementTag()) + 1
    gmsh.model.mesh.addElementsByType(
        tag, 2, np.arange(e0, e0 + len(faces), dtype=np.int64), ntags[np.asarray(faces)].ravel()
    )
    return tag


def _canonical_rows(elems: np.ndarray) -> np.ndarray:
    """Elements (k, 3) or (k, 4) in one canonical order that keeps each one's orientation: a triangle
    rotated to start at its smallest node, a tet's even permutation with its smallest node first and
    the smallest of the other three second; then the rows sorted."""
    e = np.asarray(elems, np.int64)
    if len(e) == 0:
        return e
    rows = np.arange(len(e))[:, None]
    if e.shape[1] == 3:
        e = e[rows, (np.argmin(e, axis=1)[:, None] + np.arange(3)) % 3]
    else:
        # the even permutations that put vertex i first: (i, then a cyclic order of the other three)
        even = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
        e = e[rows, even[np.argmin(e, axis=1)]]
        tail = e[:, 1:]
        tail = tail[rows, (np.argmin(tail, axis=1)[:, None] + np.arange(3)) % 3]
        e = np.concatenate([e[:, :1], tail], axis=1)
    return e[np.lexsort(e.T[::-1])]


def _collect(
    gmsh, dim: int, elem_type: int, entities: Sequence[int] | None = None, given: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, list]:
    """All nodes (compacted) and the elements of one type, per entity.

    gmsh numbers the nodes, the caller's own among them, and orders its elements differently from run
    to run (its sets are ordered by memory address), and everything downstream (the repair's visiting
    order, MMG) follows the numbering.  So the nodes at the caller's ``given`` points ((g, 3), mm) come
    first in the order given, the created ones after them sorted by coordinates, and each entity's
    elements are in :func:`_canonical_rows` order: the same input gives the same arrays in every process.
    """
    tags, coords, _ = gmsh.model.mesh.getNodes()
    order = np.argsort(tags)
    tags, coords = tags[order], coords.reshape(-1, 3)[order]
    per_entity = []
    ents = entities if entities is not None else [t for _, t in gmsh.model.getEntities(dim)]
    nn = {2: 3, 4: 4}[elem_type]
    for e in ents:
        _, enodes = gmsh.model.mesh.getElementsByType(elem_type, e)
        per_entity.append(np.searchsorted(tags, enodes).reshape(-1, nn))
    used = np.unique(np.concatenate([p.ravel() for p in per_entity])) if per_entity else np.zeros(0, np.int64)
    rank = {p.tobytes(): i for i, p in enumerate(np.asarray(given if given is not None else np.zeros((0, 3)), float))}
    where = np.array([rank.get(coords[u].tobytes(), -1) for u in used], np.int64)
    own, created = used[where >= 0][np.argsort(where[where >= 0], kind="stable")], used[where < 0]
    used = np.concatenate([own, created[np.lexsort(coords[created].T[::-1])]])
    remap = -np.ones(len(tags), np.int64)
    remap[used] = np.arange(len(used))
    return coords[used].copy(), remap, [_canonical_rows(remap[p]) for p in per_entity]


def remesh_surface(
    vertices: np.ndarray, faces: np.ndarray, size: float, feature_angle: float = 40.0
) -> tuple[np.ndarray, np.ndarray]:
    """Remesh a closed triangle surface to a target edge length (mm) with gmsh (Frontal-Delaunay 2D)."""
    with session("remesh") as gmsh:
        _add_discrete_surface(gmsh, vertices, faces)
        try:
            gmsh.model.mesh.classifySurfaces(np.radians(feature_angle), True, True, np.pi)
            gmsh.model.mesh.createGeometry()
        except Exception as exc:  # gmsh raises plain Exception, e.g. for a patch that is not a disk
            raise MeshingError(f"gmsh could not parametrise the surface for remeshing ({exc})") from None
        gmsh.model.geo.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMin", 0.5 * size)
        gmsh.option.setNumber("Mesh.MeshSizeMax", size)
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.option.setNumber("Mesh.Algorithm", 6)
        try:
            gmsh.model.mesh.generate(2)
        except Exception as exc:  # gmsh raises plain Exception
            raise MeshingError(f"gmsh could not remesh a surface at {size:.2f} mm: {exc}") from None
        pts, _, parts = _collect(gmsh, 2, 2)
        tris = np.concatenate(parts)
    return pts, tris


@dataclass(frozen=True)
class Grading:
    """Element size growing with the distance from attractor points (mm): ``near`` up to ``start``
    from the nearest point, ``far`` beyond ``end``, linear between (gmsh Distance + Threshold fields)."""

    points: np.ndarray  # (p, 3) float64, mm
    near: float
    far: float
    start: float
    end: float


def _grading_field(gmsh, grading: Grading) -> int:
    tags = [gmsh.model.geo.addPoint(*map(float, p)) for p in grading.points]
    gmsh.model.geo.synchronize()
    F = gmsh.model.mesh.field
    fd = F.add("Distance")
    F.setNumbers(fd, "PointsList", tags)
    ft = F.add("Threshold")
    F.setNumber(ft, "InField", fd)
    F.setNumber(ft, "SizeMin", grading.near)
    F.setNumber(ft, "SizeMax", grading.far)
    F.setNumber(ft, "DistMin", grading.start)
    F.setNumber(ft, "DistMax", max(grading.end, grading.start + 1e-9))
    return ft


def box_surface(box: np.ndarray, grading: Grading) -> tuple[np.ndarray, np.ndarray]:
    """Triangulated faces of the axis-aligned box (2, 3) (min/max corner, mm), sized by ``grading``
    (Frontal-Delaunay 2D); triangles oriented outward."""
    lo, hi = np.asarray(box, float)
    with session("box") as gmsh:
        geo = gmsh.model.geo
        c = [geo.addPoint(x, y, lo[2]) for x, y in ((lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1]))]
        bottom = geo.addPlaneSurface([geo.addCurveLoop([geo.addLine(c[i], c[(i + 1) % 4]) for i in range(4)])])
        ext = geo.extrude([(2, bottom)], 0, 0, float(hi[2] - lo[2]))
        faces = [bottom] + [t for d, t in ext if d == 2]
        geo.remove([(d, t) for d, t in ext if d == 3])
        geo.synchronize()
        gmsh.model.mesh.field.setAsBackgroundMesh(_grading_field(gmsh, grading))
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
        gmsh.option.setNumber("Mesh.Algorithm", 6)
        try:
            gmsh.model.mesh.generate(2)
        except Exception as exc:
            raise MeshingError(f"gmsh could not mesh the box faces: {exc}") from None
        pts, _, parts = _collect(gmsh, 2, 2, faces)
    tris = np.concatenate(parts)
    p = pts[tris]
    outward = (
        np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p.mean(axis=1) - 0.5 * (lo + hi)) > 0
    )
    return pts, np.where(outward[:, None], tris, tris[:, ::-1])


@dataclass(frozen=True)
class Corridor:
    """Finer elements (``size``, mm) within ``reach`` mm of vertical paths (x, y) from z0 to z1, in one volume."""

    paths: tuple[tuple[float, float], ...]
    z0: float
    z1: float
    size: float
    reach: float
    volume: int  # index into the volume list


@dataclass(frozen=True)
class VolumeSpec:
    """A region: its outer closed surface (index into the surface list) and the surfaces of its holes."""

    name: str
    outer: int
    holes: tuple[int, ...]
    size: float  # target edge length inside, mm


def mesh_regions(
    surfaces: Sequence[tuple[np.ndarray, np.ndarray]],
    volumes: Sequence[VolumeSpec],
    *,
    algorithm: str = "frontal",
    optimize: bool = True,
    size_max: float,
    corridor: Corridor | None = None,
    grading: Grading | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """Tetrahedralise regions bounded by closed triangle surfaces, keeping the surface triangles.

    Each surface is shared by the regions on its two sides, so the mesh is
    conforming across interfaces.  ``grading`` sizes the first volume (the box) by distance from
    the structures instead of its constant size.  ``corridor`` asks for a finer size within a
    distance of straight needle paths, inside one region only.  Returns (points (n, 3), tets (k, 4), region
    id per tet (k,) = index into ``volumes``, the triangles of each input surface as meshed).
    """
    with session("regions") as gmsh:
        stags = [_add_discrete_surface(gmsh, v, f) for v, f in surfaces]
        vtags = []
        for vol in volumes:
            loops = [gmsh.model.geo.addSurfaceLoop([stags[vol.outer]])]
            loops += [gmsh.model.geo.addSurfaceLoop([stags[h]]) for h in vol.holes]
            vtags.append(gmsh.model.geo.addVolume(loops))
        gmsh.model.geo.synchronize()
        for i, (vol, vt) in enumerate(zip(volumes, vtags)):
            gmsh.model.addPhysicalGroup(3, [vt], i + 1, name=vol.name)
        given = np.concatenate([np.asarray(v, float).reshape(-1, 3) for v, _ in surfaces])
        return _generate(gmsh, stags, vtags, volumes, algorithm, optimize, size_max, corridor, grading, given=given)


def mesh_arrangement(
    points: np.ndarray,
    patches: Sequence[np.ndarray],
    loops: Sequence[Sequence[Sequence[int]]],
    volumes: Sequence[VolumeSpec],
    *,
    volume_region: Sequence[int],
    algorithm: str = "frontal",
    optimize: bool = True,
    size_max: float,
    corridor: Corridor | None = None,
    grading: Grading | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """Tetrahedralise regions bounded by shared patches (:mod:`brachyprep.pipeline.geometry.arrangement`).

    points : (n, 3) mm, every patch's vertices (patches meeting along a curve share its points).
    patches : triangles (t, 3) into ``points``, one discrete surface each.
    loops : per gmsh volume, its closed shells as lists of patch indices, the outer shell first.
    volume_region : per gmsh volume, its region: an index into ``volumes`` (a region of several bodies
    has several gmsh volumes).  ``volumes`` give names and sizes (their ``outer`` / ``holes`` are not
    used).  gmsh builds the curves where patches meet (``createTopology``).  Returns as
    :func:`mesh_regions`, the triangles per patch.
    """
    with session("regions") as gmsh:
        ntags = np.arange(1, len(points) + 1, dtype=np.int64)
        stags = []
        for k, tris in enumerate(patches):
            tag = gmsh.model.addDiscreteEntity(2)
            if k == 0:
                gmsh.model.mesh.addNodes(2, tag, ntags, np.asarray(points, float).ravel())
            e0 = int(gmsh.model.mesh.getMaxElementTag()) + 1
            gmsh.model.mesh.addElementsByType(
                tag, 2, np.arange(e0, e0 + len(tris), dtype=np.int64), ntags[np.asarray(tris)].ravel()
            )
            stags.append(tag)
        try:
            gmsh.model.mesh.createTopology(False, False)
        except Exception as exc:  # gmsh raises plain Exception
            raise MeshingError(f"gmsh could not build the interfaces' topology: {exc}") from None
        vtags = []
        for shells in loops:
            vtags.append(
                gmsh.model.geo.addVolume([gmsh.model.geo.addSurfaceLoop([stags[i] for i in sh]) for sh in shells])
            )
        gmsh.model.geo.synchronize()
        for i, vol in enumerate(volumes):
            gmsh.model.addPhysicalGroup(3, [vt for vt, k in zip(vtags, volume_region) if k == i], i + 1, name=vol.name)
        return _generate(
            gmsh, stags, vtags, volumes, algorithm, optimize, size_max, corridor, grading, list(volume_region), points
        )


def _generate(
    gmsh,
    stags: list[int],
    vtags: list[int],
    volumes: Sequence[VolumeSpec],
    algorithm: str,
    optimize: bool,
    size_max: float,
    corridor: Corridor | None,
    grading: Grading | None,
    of: list[int] | None = None,
    given: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """Size fields, options and the 3D generation for :func:`mesh_regions` / :func:`mesh_arrangement`.
    ``of``: each gmsh volume's index into ``volumes`` (default: one volume each, in order); ``given``: the
    caller's surface points (mm), which keep their order in the result (:func:`_collect`)."""
    of = list(range(len(vtags))) if of is None else of
    fields = []
    if grading is not None:
        # The box: graded by distance from the structures (its faces were meshed the same way).
        # No Restrict needed: inside the structures their own smaller constants win the Min.
        fields.append(_grading_field(gmsh, grading))
    for i, vol in enumerate(volumes):
        if i == 0 and grading is not None:
            continue
        f = gmsh.model.mesh.field.add("Constant")
        gmsh.model.mesh.field.setNumber(f, "VIn", vol.size)
        gmsh.model.mesh.field.setNumber(f, "VOut", size_max)
        gmsh.model.mesh.field.setNumbers(f, "VolumesList", [vt for vt, k in zip(vtags, of) if k == i])
        fields.append(f)
    fmin = gmsh.model.mesh.field.add("Min")
    gmsh.model.mesh.field.setNumbers(fmin, "FieldsList", fields)
    if corridor is not None:
        # Free geometric lines along the needle paths feed a Distance field; they are meshed
        # as 1D elements but belong to no tet, so _collect drops their nodes.
        curves = []
        for x, y in corridor.paths:
            a = gmsh.model.geo.addPoint(x, y, corridor.z0)
            b = gmsh.model.geo.addPoint(x, y, corridor.z1)
            curves.append(gmsh.model.geo.addLine(a, b))
        gmsh.model.geo.synchronize()
        fd = gmsh.model.mesh.field.add("Distance")
        gmsh.model.mesh.field.setNumbers(fd, "CurvesList", curves)
        gmsh.model.mesh.field.setNumber(
            fd, "Sampling", max(20, int((corridor.z1 - corridor.z0) / (0.5 * corridor.size)))
        )
        ft = gmsh.model.mesh.field.add("Threshold")
        gmsh.model.mesh.field.setNumber(ft, "InField", fd)
        gmsh.model.mesh.field.setNumber(ft, "SizeMin", corridor.size)
        gmsh.model.mesh.field.setNumber(ft, "SizeMax", size_max)
        gmsh.model.mesh.field.setNumber(ft, "DistMin", corridor.reach)
        gmsh.model.mesh.field.setNumber(ft, "DistMax", corridor.reach + corridor.size)
        fr = gmsh.model.mesh.field.add("Restrict")
        gmsh.model.mesh.field.setNumber(fr, "InField", ft)
        gmsh.model.mesh.field.setNumbers(fr, "VolumesList", [vt for vt, k in zip(vtags, of) if k == corridor.volume])
        fields.append(fr)
        gmsh.model.mesh.field.setNumbers(fmin, "FieldsList", fields)
    gmsh.model.mesh.field.setAsBackgroundMesh(fmin)
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 1)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
    gmsh.option.setNumber("Mesh.Algorithm3D", ALGORITHMS_3D[algorithm])
    gmsh.option.setNumber("Mesh.Optimize", 1 if optimize else 0)
    gmsh.option.setNumber("Mesh.OptimizeNetgen", 1 if optimize else 0)
    gmsh.option.setNumber("Mesh.OptimizeThreshold", 0.3)
    gmsh.option.setNumber("Mesh.Smoothing", 5 if optimize else 0)
    try:
        gmsh.model.mesh.generate(3)
    except Exception as exc:
        raise MeshingError(
            f"gmsh could not mesh the volume ({algorithm}): {exc}",
            hint='check the surfaces (brachyprep build --until tile writes them) or try mesh.algorithm = "delaunay"',
        ) from None
    pts, remap, parts = _collect(gmsh, 3, 4, vtags, given)
    tets = np.concatenate(parts)
    region = np.concatenate([np.full(len(p), of[i], np.int32) for i, p in enumerate(parts)])
    tri_parts = [gmsh.model.mesh.getElementsByType(2, st)[1] for st in stags]
    all_tags, _, _ = gmsh.model.mesh.getNodes()
    srt = np.sort(all_tags)
    tris = [remap[np.searchsorted(srt, t)].reshape(-1, 3) for t in tri_parts]
    return pts, tets, region, tris


def _child(fn, args: tuple, kwargs: dict):
    """Run in the child process: the result, or the MeshingError's message and hint (exceptions with
    keyword-only arguments do not survive pickling)."""
    global _LOCK
    _LOCK = threading.Lock()  # another thread of the parent may have held it at the fork: start free
    # a parent killed mid-build left an idle pool child waiting for ever, holding its stdout and stderr open;
    # gmsh's calls release the GIL (ctypes), so the watch runs while the child meshes too
    exit_with_parent(CHILD_PARENT_POLL_S)
    try:
        return ("ok", fn(*args, **kwargs))
    except MeshingError as e:
        return ("error", e.message, e.hint)


#: seconds between the child's looks at its parent (a child whose parent was killed ends itself)
CHILD_PARENT_POLL_S = 1.0


def run_isolated(fn, *args, what: str = "meshing", **kwargs):
    """``fn(*args, **kwargs)`` in a forked child process, so that a crash inside gmsh (it has been seen to
    end the process with a segmentation fault on surfaces that touch) is a MeshingError for the
    caller to handle, not the end of the build.  ``fn`` and its result must pickle; costs one fork."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("fork")) as pool:
        try:
            out = pool.submit(_child, fn, args, kwargs).result()
        except BrokenProcessPool:
            raise MeshingError(
                f"gmsh crashed while {what}", hint="check the surfaces (brachyprep build --until tile writes them)"
            ) from None
    if out[0] == "error":
        raise MeshingError(out[1], hint=out[2])
    return out[1]


def mesh_regions_isolated(*args, **kwargs) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """:func:`mesh_regions` in a child process (:func:`run_isolated`): same arguments and result."""
    what = f"meshing the volume ({kwargs.get('algorithm', 'frontal')})"
    return run_isolated(mesh_regions, *args, what=what, **kwargs)


def mesh_arrangement_isolated(*args, **kwargs) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """:func:`mesh_arrangement` in a child process (:func:`run_isolated`): same arguments and result."""
    what = f"meshing the shared interfaces ({kwargs.get('algorithm', 'frontal')})"
    return run_isolated(mesh_arrangement, *args, what=what, **kwargs)


#: VTK's 10-node tet order to gmsh's: the edge nodes of (1, 3) and (2, 3) trade places.
VTK_TO_GMSH_TET10 = [0, 1, 2, 3, 4, 5, 6, 7, 9, 8]


def write_msh(
    path: Path,
    points: np.ndarray,
    cells: np.ndarray,
    region: np.ndarray,
    names: list[str],
    fixed: np.ndarray,
    version: str = "4.1",
) -> None:
    """Write a tet mesh as Gmsh MSH (ASCII, ``version`` "4.1" or "2.2") through gmsh's own writer: one
    discrete volume and physical group per region (tag = region id + 1, named after it) and a physical
    group "fixed" (dimension 0, tag = number of regions + 1) of point elements at the held nodes.  Node
    tags are the node ids + 1 and, in MSH 4.1, a tet's element tag is its index + 1 (gmsh renumbers
    2.2's elements); the file lists the tets region by region.

    points (N, 3) mm; cells (k, 4) or (k, 10) in VTK order (reordered to gmsh's here); region (k,);
    fixed (f,) node ids.  gmsh deduces the format from the suffix, so it writes ``<path>.msh`` first,
    then renames it onto ``path``."""
    quadratic = cells.shape[1] == 10
    etype = 11 if quadratic else 4
    gcells = np.asarray(cells, np.int64)[:, VTK_TO_GMSH_TET10] if quadratic else np.asarray(cells, np.int64)
    scratch = Path(str(path) + ".msh")
    with session("export") as g:
        present = [r for r in range(len(names)) if np.any(region == r)]
        for r in present:
            g.model.addDiscreteEntity(3, r + 1)
        g.model.mesh.addNodes(3, present[0] + 1, np.arange(1, len(points) + 1), np.asarray(points, float).ravel())
        for r in present:  # a tet's element tag is its index in ``cells`` + 1, whatever its region
            sel = np.flatnonzero(region == r)
            g.model.mesh.addElementsByType(r + 1, etype, sel + 1, (gcells[sel] + 1).ravel())
            g.model.addPhysicalGroup(3, [r + 1], r + 1, name=names[r])
        first = len(cells) + 1
        if len(fixed):
            g.model.addDiscreteEntity(0, 1)
            g.model.mesh.addElementsByType(1, 15, np.arange(first, first + len(fixed)), np.asarray(fixed) + 1)
            g.model.addPhysicalGroup(0, [1], len(names) + 1, name="fixed")
        g.option.setNumber("Mesh.MshFileVersion", float(version))
        g.option.setNumber("Mesh.Binary", 0)
        g.option.setNumber("Mesh.SaveAll", 0)
        g.write(str(scratch))
    os.replace(scratch, path)


def element_qualities(points: np.ndarray, tets: np.ndarray, measures: Sequence[str] = ("minSICN", "gamma")) -> dict:
    """gmsh's own element quality measures of a linear tet mesh (points (n, 3) mm, tets (k, 4)): name ->
    (k,) values, 1 for the regular tet; "minSICN" (the signed inverse condition number, negative for an
    inverted tet) and "gamma" (inscribed over circumscribed radius, normalised) among them
    (gmsh.model.mesh.getElementQualities).  The mesh is loaded as a discrete volume in a session."""
    with session("quality") as g:
        g.model.addDiscreteEntity(3, 1)
        g.model.mesh.addNodes(3, 1, np.arange(1, len(points) + 1), np.asarray(points, float).ravel())
        tags = np.arange(1, len(tets) + 1)
        g.model.mesh.addElementsByType(1, 4, tags, (np.asarray(tets, np.int64) + 1).ravel())
        return {m: np.asarray(g.model.mesh.getElementQualities(tags, m), float) for m in measures}
