"""Stage ``renumber``: right-handed tetrahedra, bandwidth-reducing node order, connectivity (thesis 3.4).

* Every tet gets positive signed volume (3.1): a negative one has its corners 3
  and 4 swapped.  A degenerate tet (|volume| below ``tol.degenerate_tet`` x its
  mean edge cubed) is an error, never passed on.
* Nodes are renumbered by reverse Cuthill-McKee (scipy) on the node graph, to
  reduce the stiffness bandwidth/profile; bandwidth before and after is reported.
* The node-to-element connectivity (the thesis's NEconn) is produced as CSR.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from brachyprep.pipeline.engine.dag import register_stage
from brachyprep.pipeline.engine.scene import Scene
from brachyprep.pipeline.geometry import quality
from brachyprep.pipeline.stages.mesh import MeshResult
from brachyprep.runtime.errors import MeshingError
from brachyprep.runtime.geometry import right_handed  # re-exported: the stage's rule
from brachyprep.runtime.tolerances import tol

__all__ = [
    "RenumberConfig",
    "TetMesh",
    "renumber",
    "right_handed",
    "rcm_order",
    "bandwidth",
    "node_elements",
    "configure",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RenumberConfig:
    degenerate: float = tol.degenerate_tet


def configure(scene: Scene) -> RenumberConfig:
    return RenumberConfig()


@dataclass(frozen=True)
class TetMesh:
    """The simulation mesh: right-handed tets in bandwidth-reducing node order.

    points : (n, 3) float64, mm, scene frame.  tets : (k, 4) int64, positive signed volume.
    region : (k,) int32.  fixed : (f,) int64 nodes.  interfaces : per structure, (t, 3) triangles.
    node_elements : CSR (indptr (n+1,), indices) of the tets around each node (NEconn).
    perm : (n,) int64, new index -> index in the mesh stage's numbering.
    """

    points: np.ndarray
    tets: np.ndarray
    region: np.ndarray
    region_names: tuple[str, ...]
    region_materials: tuple[str, ...]
    fixed: np.ndarray
    interfaces: tuple[tuple[str, np.ndarray], ...]
    box: np.ndarray
    node_elements: tuple[np.ndarray, np.ndarray]
    perm: np.ndarray
    flipped: int
    bandwidth_before: int
    bandwidth_after: int
    conformity: dict
    warnings: tuple[str, ...] = ()
    #: the mesh stage's warnings, carried for the quality report (not re-reported as this stage's own)
    mesh_warnings: tuple[str, ...] = ()

    def summary(self) -> dict:
        return {
            "nodes": int(len(self.points)),
            "tets": int(len(self.tets)),
            "flipped": self.flipped,
            "bandwidth_nodes_before": self.bandwidth_before,
            "bandwidth_nodes_after": self.bandwidth_after,
            "bandwidth_dofs_after": 3 * self.bandwidth_after + 2,
            "conformity": self.conformity,
        }


def _graph(n: int, tets: np.ndarray):
    from scipy.sparse import coo_matrix

    pairs = tets[:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]].reshape(-1, 2)
    i = np.r_[pairs[:, 0], pairs[:, 1]]
    j = np.r_[pairs[:, 1], pairs[:, 0]]
    return coo_matrix((np.ones(len(i), np.int8), (i, j)), shape=(n, n)).tocsr()


def bandwidth(tets: np.ndarray) -> int:
    """Node-level bandwidth: max |i - j| over nodes sharing a tet."""
    t = np.asarray(tets)
    return int((t.max(axis=1) - t.min(axis=1)).max()) if len(t) else 0


def rcm_order(n: int, tets: np.ndarray) -> np.ndarray:
    """Reverse Cuthill-McKee node order (new -> old)."""
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    return np.asarray(reverse_cuthill_mckee(_graph(n, tets), symmetric_mode=True), dtype=np.int64)


def node_elements(n: int, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CSR (indptr, indices): the tets incident to each node, ascending."""
    node = np.asarray(tets).ravel()
    elem = np.repeat(np.arange(len(tets)), 4)
    order = np.lexsort((elem, node))
    counts = np.bincount(node, minlength=n)
    indptr = np.r_[0, np.cumsum(counts)].astype(np.int64)
    return indptr, elem[order].astype(np.int64)


@register_stage("renumber", inputs=("mesh",), configure=configure, version="1")
def renumber(m: MeshResult, cfg: RenumberConfig) -> TetMesh:
    """Right-handed tets, reverse Cuthill-McKee node order, node-to-element connectivity."""
    n = len(m.points)
    used = np.unique(m.tets)
    if len(used) != n:
        raise MeshingError(f"the mesh has {n - len(used)} nodes that belong to no tetrahedron")
    tets, flipped = right_handed(m.points, m.tets, cfg.degenerate)
    before = bandwidth(tets)
    perm = rcm_order(n, tets)
    inv = np.empty(n, np.int64)
    inv[perm] = np.arange(n)
    tets = inv[tets]
    points = m.points[perm]
    interfaces = tuple((name, inv[t]) for name, t in m.interfaces)
    inner = {name: i for i, name in enumerate(m.region_names)}
    conf = quality.conformity(tets, m.region, dict(interfaces), inner)
    if not all(c["conforming"] for c in conf.values()):
        bad = [k for k, c in conf.items() if not c["conforming"]]
        raise MeshingError(f"the mesh is not conforming across the surface of {', '.join(bad)}")
    after = bandwidth(tets)
    log.info("renumber: %d tets flipped, bandwidth %d -> %d nodes", flipped, before, after)
    return TetMesh(
        points=points,
        tets=tets,
        region=m.region,
        region_names=m.region_names,
        region_materials=m.region_materials,
        fixed=np.sort(inv[m.fixed]),
        interfaces=interfaces,
        box=m.box,
        node_elements=node_elements(n, tets),
        perm=perm,
        flipped=flipped,
        bandwidth_before=before,
        bandwidth_after=after,
        conformity=conf,
        mesh_warnings=tuple(m.warnings),
    )
