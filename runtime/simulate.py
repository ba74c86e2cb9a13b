"""Quasi-static needle insertion into a bundle's tissue model (thesis ch. 2 and 5.5).

One call of :meth:`Simulator.step` is one iteration of the thesis's loop (Fig. 5.2): locate the
needle from its base pose and last deflection; add a contact node if the tip entered a new element;
service every contact node's stick/slip automaton (Alg. 5.3) with the rank-one boundary-condition
switch; solve the condensed working system; project the contact forces onto the needle knots
(2.32); integrate them into the base force and torque (2.33-2.34); deflect the needle (damped, 2.7).

Frames and units: everything is in the scene frame (mm, N) unless a name says otherwise.  The
needle frame has its base at the origin and the shaft along +z; ``rotation`` maps needle-frame
vectors to the scene frame.  Each contact node's local frame has its columns (x, y, z) = (lateral,
shaft tangent, lateral), y along the shaft as in the thesis (Fig. 2.2).

Choices where the thesis leaves room (see README, *Simulation*):

* **Contact node added when the tip enters a new element** (2.5) by *node relocation*: the new
  element's corner closest to the tip (among the nodes whose K^-1 columns the bundle stores) joins
  the working set stuck at the tip, and its rest position is moved so that its current displacement
  is unchanged: no force jump.  K is not re-assembled for the moved node (the thesis's remeshing,
  2.6, would); the distance each node was moved is reported as the approximation's error
  (``StepResult.relocation``, mm), next to the element size it compares with.
* **Puncture**: the node added when the tip crosses into a different region (or into the tissue
  from outside) holds the tip until its axial force exceeds that region's puncture force; then it
  slips and becomes an ordinary shaft node.  Inside one region a new node takes the friction
  threshold at once.
* **Motion direction** (Alg. 5.3's "TipMotion") is taken from the needle base's motion along the
  shaft, the user's input: the tip's own axial motion also carries the needle's bending (second
  order), which would flip the direction at a standstill.
* **Friction** of a contact node = the friction per mm of the material it was added in x the needle
  length it represents: from it to the next contact node towards the tip, or to the tip (5.5).  It is
  the static threshold of a stuck node and the axial force of a slipping one.
* **Local frames** follow the needle each step (2.11, 2.19).  KW is rebuilt from B^T C B when a
  frame turned by more than ``tol.frame_update`` (O(r^3) with r <= 60 dofs: tens of microseconds),
  instead of the thesis's incremental rotation, which accumulates rounding; between rebuilds
  stick/slip changes are rank-one sweeps.
* **Needle coupling**: the tissue forces of this step deflect the needle for the next step, with the
  damping gain ``needle_gain`` (the thesis's velocity gain, u_i = u_{i-1} + k (u* - u_{i-1}));
  ``coupling_iterations`` > 1 repeats the solve within a step, and the step reports the change of the
  needle deflection in its last iteration (``coupling_change``, mm) so convergence is visible.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from brachyprep.runtime import fem
from brachyprep.runtime.bundle import Bundle, open_bundle
from brachyprep.runtime.errors import ConfigError, FemError
from brachyprep.runtime.needle import NeedleModel, needle_diameter
from brachyprep.runtime.tolerances import tol
from brachyprep.runtime.working import WorkingSystem

__all__ = ["Simulator", "StepResult", "Contact"]

log = logging.getLogger(__name__)


@dataclass
class Contact:
    """A working node on the needle.

    node : tissue node id; rest : (3,) its rest position (mm; the nominal one unless relocated);
    s : arclength on the needle from the base (mm); stuck : stick/slip state; threshold : friction
    (or puncture) force, N; region : the region it was added in; puncture : threshold is the
    region's puncture force (the node holds the tip); slip_sign : +1/-1, direction of the friction
    force on the tissue along the shaft while slipping; relocation : how far its rest position was
    moved without updating K (mm; 0 when remeshed exactly).
    """

    node: int
    rest: np.ndarray
    s: float
    stuck: bool = True
    threshold: float = 0.0
    region: int = 0
    puncture: bool = False
    slip_sign: float = 1.0
    relocation: float = 0.0
    remeshed: bool = False


@dataclass
class StepResult:
    """One simulation step (scene frame, mm, N, N mm).

    force : (3,) force of the tissue on the needle, summed at the base (2.33).
    torque : (3,) its moment about the base (2.34), N mm.
    tip : (3,) tip position; knots : (s + 1, 3) needle knot positions (base first).
    nodes, stuck : contact node ids and their states; positions, forces : (w, 3) their positions and
    the forces the needle puts on them.  displacements : (m, 3) of the nodes asked for, or None.
    events : what happened ("added 412 prostate", "punctured prostate", "released 87", ...).
    relocation : largest rest-position move of a current contact node (node-relocation error), mm.
    coupling_change : max change of the needle deflection in the step's last coupling iteration, mm.
    """

    depth: float
    tip: np.ndarray
    force: np.ndarray
    torque: np.ndarray
    knots: np.ndarray
    nodes: np.ndarray
    stuck: np.ndarray
    positions: np.ndarray
    forces: np.ndarray
    displacements: np.ndarray | None = None
    events: list = field(default_factory=list)
    relocation: float = 0.0
    coupling_change: float = 0.0
    switches: int = 0

    @property
    def axial_force(self) -> float:
        """Resistance to insertion, N: minus the base force along the needle's nominal axis (+z)."""
        return float(-self.force[2])


def _frames(t: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """(w, 3, 3) right-handed local frames, columns (e1, t, e1 x t); e1 = ``lateral`` made orthogonal to each unit t (w, 3)."""
    e1 = lateral[None, :] - (t @ lateral)[:, None] * t
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return np.stack([e1, t, _cross(e1, t)], axis=2)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (m, 3) arrays (np.cross costs ~20 us per call at this size)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


class Simulator:
    """Needle insertion into the tissue of a bundle.

    bundle : path or open :class:`Bundle` (read lazily: the mesh at start; K^-1 rows of the contact
        nodes as they join; whole K^-1 columns only if TRUS needs every node's displacement).
    needle : "flexible" (TET4 needle mesh, thesis 2.7/3.5) or "rigid".
    coupling : "implicit" (default: the needle deflection and the tissue forces solved together, exactly,
        for the step's stick/slip states) or "damped" (the thesis's scheme: this step's tissue forces
        deflect the needle for the next step, scaled by ``needle_gain``).
    needle_gain : damping gain of the "damped" deflection update (0 < k <= 1).
    coupling_iterations : "damped" needle-tissue solves per step (1 = the thesis's haptic loop).
    remesh : how a node joins the needle when the tip enters a new element (2.5-2.6): "relocate"
        (default: its rest position moves onto the tip's nominal image, K unchanged; the move is
        reported as the error) or "exact" (the node is moved in the mesh, K is updated with the
        moved elements' stiffness (2.25) and refactorised: the thesis's remeshing, exact, ~10-100 ms
        per added node instead of microseconds; K^-1 then comes from that factorisation).
    needle_strain : "linear" (default) or "quadratic": the needle's Green-Lagrange strain (2.30).  Each
        step then adds to the linear coupled solve the needle's nonlinear correction under the last
        step's forces (Newton on the needle mesh, warm-started: ~0.1-0.3 s per step, an offline
        option); where that does not converge the step says so and stays linear.
    """

    def __init__(self, bundle: str | Path | Bundle, *, needle: str = "flexible", coupling: str = "implicit",
                 needle_gain: float = 0.5, coupling_iterations: int = 1, remesh: str = "relocate",
                 needle_strain: str = "linear", needle_model: NeedleModel | None = None):
        self.bundle = bundle if isinstance(bundle, Bundle) else open_bundle(bundle)
        if needle not in ("flexible", "rigid"):
            raise ConfigError(f"needle must be 'flexible' or 'rigid' (got {needle!r})")
        if coupling not in ("implicit", "damped"):
            raise ConfigError(f"coupling must be 'implicit' or 'damped' (got {coupling!r})")
        self.coupling = coupling
        if not 0 < needle_gain <= 1:
            raise ConfigError(f"needle_gain must be in (0, 1] (got {needle_gain})")
        if coupling_iterations < 1:
            raise ConfigError(f"coupling_iterations must be >= 1 (got {coupling_iterations})")
        if needle_strain not in ("linear", "quadratic"):
            raise ConfigError(f"needle_strain must be 'linear' or 'quadratic' (got {needle_strain!r})")
        if needle_strain == "quadratic" and (needle != "flexible" or coupling != "implicit"):
            raise ConfigError("needle_strain='quadratic' needs needle='flexible' and coupling='implicit'")
        self.needle_strain = needle_strain
        if remesh not in ("relocate", "exact"):
            raise ConfigError(f"remesh must be 'relocate' or 'exact' (got {remesh!r})")
        self.remesh = remesh
        b = self.bundle
        self.points = b.points
        self.tets = b.tets
        self.region = b.region
        self.region_names = b.region_names
        self.friction = b.read("/regions/friction_per_mm").astype(float)
        self.puncture = b.read("/regions/puncture_force").astype(float)
        self.box = b.read("/mesh/box")
        na = b.attrs("/needle")
        self.needle_kind = needle
        self.needle = needle_model or NeedleModel.build(
            length=float(na["length"]), diameter=needle_diameter(int(na["gauge"])),
            youngs_modulus=float(na["youngs_modulus"]), poissons_ratio=float(na["poissons_ratio"]),
            sections=int(na["sections"]))
        self._knot_nominal = np.zeros((self.needle.sections + 1, 3))  # the straight needle, needle frame
        self._knot_nominal[:, 2] = self.needle.knot_z
        self.gain = float(needle_gain)
        self.coupling_iterations = int(coupling_iterations)
        stored = b.kinv_nodes()
        self._col = {int(v): j for j, v in enumerate(stored)}
        self._stored = np.zeros(len(self.points), bool)
        self._stored[stored] = True
        self._rows: dict[int, np.ndarray] = {}  # node -> its (3, 3c) rows of the stored K^-1 block
        self._block: np.ndarray | None = None
        self._prepare_tube(stored)
        if remesh == "exact":
            self._init_exact()
        self.reset()

    # ------------------------------------------------------------------ setup
    def _prepare_tube(self, stored: np.ndarray) -> None:
        """Affine maps of the tets touching a stored node: where the tip can be located (mm^-1)."""
        touch = self._stored[self.tets].any(axis=1)
        self._tube = np.flatnonzero(touch)
        g, _ = fem.shape_gradients(self.points, self.tets[self._tube])
        self._tube_inv = g[:, 1:].copy()  # rows: the gradients of corners 1-3 (the inverse Jacobian)
        self._tube_p0 = self.points[self.tets[self._tube, 0]]
        self._tube_pos = np.full(len(self.tets), -1, np.int64)
        self._tube_pos[self._tube] = np.arange(len(self._tube))
        self._node_el = (self.bundle.read("/mesh/node_elements/indptr"), self.bundle.read("/mesh/node_elements/indices"))
        self._rings: dict[int, np.ndarray] = {}

    def _ring(self, e: int) -> np.ndarray:
        """Tube positions of tet e and the tube tets sharing a node with it (cached)."""
        if e not in self._rings:
            ptr, idx = self._node_el
            around = np.unique(np.concatenate([idx[ptr[v]:ptr[v + 1]] for v in self.tets[e]]))
            pos = self._tube_pos[around]
            self._rings[e] = np.concatenate([[self._tube_pos[e]], pos[(pos >= 0) & (around != e)]])
        return self._rings[e]

    def _init_exact(self) -> None:
        b = self.bundle
        self._K = b.K().tocsr()
        self._fixed_dof = np.zeros(self._K.shape[0], bool)
        self._fixed_dof[fem.node_dofs(b.read("/fem/fixed_nodes"))] = True
        self._E_el = b.read("/regions/youngs_modulus").astype(float)[self.region]
        self._nu_el = b.read("/regions/poissons_ratio").astype(float)[self.region]
        self._stored[:] = True  # every column is available from the factorisation
        self._lu = None
        self.remesh_seconds: list[float] = []

    def _factor(self):
        if self._lu is None:
            import scipy.sparse.linalg as spla

            self._lu = spla.splu(self._K.tocsc())
        return self._lu

    def _exact_columns(self) -> np.ndarray:
        """(3n, 3w) columns of the current K'^-1 at the contact nodes' dofs (cached per contact set)."""
        if self._Xw is None:
            dofs = fem.node_dofs([c.node for c in self.contacts])
            E = np.zeros((self._K.shape[0], len(dofs)))
            E[dofs, np.arange(len(dofs))] = 1.0
            self._Xw = self._factor().solve(E)
        return self._Xw

    def _move_node(self, node: int, target: np.ndarray) -> bool:
        """Remesh (2.25): move ``node``'s nominal position to ``target``, K' = K - sum Ke(P) + sum Ke(P').
        False (and nothing changed) if the node is fixed or a surrounding tet would invert."""
        if self._fixed_dof[3 * node]:
            return False
        ptr, idx = self._node_el
        els = idx[ptr[node]:ptr[node + 1]]
        trial = self.nominal.copy()
        trial[node] = target
        try:
            new = fem.element_stiffness(trial, self.tets[els], self._E_el[els], self._nu_el[els])
        except FemError:
            return False  # a surrounding tet would turn inside out
        g, vol = fem.shape_gradients(trial, self.tets[els])
        edges = trial[self.tets[els]][:, [1, 2, 3, 2, 3, 3]] - trial[self.tets[els]][:, [0, 0, 0, 1, 1, 2]]
        if np.any(vol < tol.degenerate_tet * np.linalg.norm(edges, axis=2).mean(axis=1) ** 3):
            return False
        old = fem.element_stiffness(self.nominal, self.tets[els], self._E_el[els], self._nu_el[els])
        dofs = fem.node_dofs(self.tets[els].ravel()).reshape(len(els), 12)
        dK = new - old
        keep = ~self._fixed_dof[dofs]
        dK *= keep[:, :, None] & keep[:, None, :]  # fixed dofs keep their identity rows and columns
        self._K = (self._K + fem.assemble(dK, self.tets[els], len(self.points))).tocsr()
        self.nominal = trial
        self._lu, self._Xw = None, None
        pos = self._tube_pos[els]
        ok = pos >= 0
        self._tube_inv[pos[ok]] = g[ok, 1:]  # the shape gradients of corners 1-3 are the inverse Jacobian's rows
        self._tube_p0[pos[ok]] = trial[self.tets[els[ok], 0]]
        return True

    def nominal_points(self) -> np.ndarray:
        """(n, 3) the nominal mesh as the simulation uses it (mm): remeshed nodes moved ("exact"), or the
        current contact nodes at their relocated rest positions ("relocate").  TRUS synthesis maps
        pixels through this mesh."""
        if self.remesh == "exact":
            return self.nominal
        P = self.points.copy()
        for c in self.contacts:
            P[c.node] = c.rest
        return P

    def reset(self) -> None:
        """Back to the needle outside the tissue, nothing in contact."""
        self.contacts: list[Contact] = []
        self.u_hat = np.zeros((self.needle.sections + 1, 3))  # needle deflection, needle frame
        self._u_nl: np.ndarray | None = None  # quadratic needle: last mesh displacement
        self._delta = np.zeros(3 * self.needle.sections)  # quadratic needle: knot correction over linear
        self.ws: WorkingSystem | None = None
        self._C_w: np.ndarray | None = None  # condensed compliance of the current contact set
        self._Xw: np.ndarray | None = None  # remesh "exact": K'^-1 columns of the contact set
        if self.remesh == "exact":
            if hasattr(self, "nominal") and not np.array_equal(self.nominal, self.points):
                self._init_exact()  # back to the bundle's mesh and its K
                self._prepare_tube(self.bundle.kinv_nodes())
                self._stored[:] = True
            self.nominal = self.points.copy()
        self._frames: np.ndarray | None = None
        self._f_local = np.zeros(0)
        self.tip_element = -1
        self.tip_region = -1
        self._base_prev: np.ndarray | None = None
        self.direction = 0.0
        self.steps = 0
        self._last_pos = np.zeros((0, 3))

    # ------------------------------------------------------------------ poses
    def hole_xy(self, hole: str) -> np.ndarray:
        """(2,) scene x, y of a template hole (e.g. ``"D4"``, ``"c3.5"``), mm."""
        names = [str(n) for n in self.bundle.read("/template/hole_names")]
        key = str(hole).strip()
        if key not in names:
            raise ConfigError(f"template hole '{hole}' is not in this bundle's template",
                              hint=f"holes over the target: {' '.join(str(h) for h in self.bundle.read('/template/holes_over_target'))}")
        return self.bundle.read("/template/hole_xy")[names.index(key)]

    def pose(self, hole: str, depth: float) -> tuple[np.ndarray, np.ndarray]:
        """Base position and rotation for a straight insertion through ``hole``, the tip ``depth`` mm past
        the tissue's entry face (the box face at its smallest z, where the template sits)."""
        x, y = self.hole_xy(hole)
        z0 = float(self.box[0, 2])
        return np.array([x, y, z0 + depth - self.needle.length]), np.eye(3)

    # ------------------------------------------------------------------ K^-1 access
    def _node_rows(self, node: int) -> np.ndarray:
        if node not in self._rows:
            if self._block is not None:
                self._rows[node] = self._block[3 * node:3 * node + 3]
            else:
                ds = self.bundle.dataset("/fem/kinv/block")
                self._rows[node] = np.asarray(ds[3 * node:3 * node + 3, :], dtype=np.float64)
        return self._rows[node]

    def _prefetch(self, point: np.ndarray, axis: np.ndarray) -> None:
        """Read, in one go, the K^-1 rows of the stored nodes within ``tol.sim_prefetch_radius`` of the
        needle line (so adding contact nodes later is a cache hit, not an HDF5 read in the loop)."""
        if self._block is not None or self.remesh == "exact":
            return
        stored = np.flatnonzero(self._stored)
        rel = self.points[stored] - point
        d = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
        want = [int(v) for v in stored[d <= tol.sim_prefetch_radius] if int(v) not in self._rows]
        if not want:
            return
        rows = fem.node_dofs(sorted(want))
        block = np.asarray(self.bundle.dataset("/fem/kinv/block")[rows, :], dtype=np.float64)
        for k, v in enumerate(sorted(want)):
            self._rows[v] = block[3 * k:3 * k + 3]

    def _cols(self, nodes) -> np.ndarray:
        return fem.node_dofs([self._col[int(n)] for n in nodes])

    def compliance_w(self) -> np.ndarray:
        """(3w, 3w) condensed compliance of the contact nodes, scene frame, mm/N (thesis 2.2)."""
        nodes = [c.node for c in self.contacts]
        if self.remesh == "exact":
            C = self._exact_columns()[fem.node_dofs(nodes)]
            return 0.5 * (C + C.T)
        cols = self._cols(nodes)
        return np.vstack([self._node_rows(n)[:, cols] for n in nodes])

    def displacements(self, nodes=None) -> np.ndarray:
        """(m, 3) displacements (mm) of any nodes (default all) for the current contact forces:
        u = (K^-1)_01 f_1 (2.2), reading only the K^-1 rows asked for."""
        nodes = np.arange(len(self.points)) if nodes is None else np.asarray(nodes, np.int64).reshape(-1)
        if not self.contacts:
            return np.zeros((len(nodes), 3))
        f = self._forces_scene().ravel()
        rows = fem.node_dofs(nodes)
        if self.remesh == "exact":
            return (self._exact_columns()[rows] @ f).reshape(-1, 3)
        cols = self._cols([c.node for c in self.contacts])
        if len(nodes) > tol.sim_row_read_nodes:
            ds = self.bundle.dataset("/fem/kinv/block")
            if self._block is None and ds.size * 8 <= tol.sim_block_cache_bytes:
                self._block = np.asarray(ds[()], dtype=np.float64)  # small enough: read once, keep
            if self._block is not None:
                return (self._block[rows][:, cols] @ f).reshape(-1, 3)
            order = np.argsort(cols)  # too big to keep: read just the contact columns (h5py wants them sorted)
            A = np.empty((ds.shape[0], len(cols)))
            A[:, order] = ds[:, cols[order]]
            return (A[rows] @ f).reshape(-1, 3)
        return np.vstack([self._node_rows(int(n))[:, cols] @ f for n in nodes]).reshape(-1, 3)

    # ------------------------------------------------------------------ geometry
    def locate(self, x: np.ndarray, near: int = -1) -> tuple[int, np.ndarray]:
        """The tet (of those near the template paths) containing nominal point x, and its weights; (-1, None) if none.

        near : a tet to try first with the tets sharing a node with it (neighbour coherence: the tip
        moves little per step), before all tets of the tube.
        """
        if near >= 0 and self._tube_pos[near] >= 0:
            e, w = self._best(x, self._ring(near))
            if e >= 0:
                return e, w
        return self._best(x, slice(None))

    def _best(self, x: np.ndarray, among) -> tuple[int, np.ndarray | None]:
        """Of the tube tets ``among`` (positions), the one whose smallest weight at x is largest, if it holds x."""
        lam = np.einsum("kij,kj->ki", self._tube_inv[among], x - self._tube_p0[among])
        w = np.concatenate([1 - lam.sum(axis=1, keepdims=True), lam], axis=1)
        worst = w.min(axis=1)
        i = int(np.argmax(worst))
        if worst[i] < -tol.sim_locate:
            return -1, None
        return int(self._tube[among][i]), w[i]

    def _knots(self, base: np.ndarray, R: np.ndarray) -> np.ndarray:
        return base + (self._knot_nominal + self.u_hat) @ R.T

    def _forces_scene(self) -> np.ndarray:
        """(w, 3) forces the needle puts on the contact nodes (scene frame, N)."""
        if not self.contacts:
            return np.zeros((0, 3))
        fl = self._f_local.reshape(-1, 3)
        return np.einsum("wij,wj->wi", self._frames, fl)

    # ------------------------------------------------------------------ contact set
    def _rebuild(self, frames: np.ndarray) -> None:
        fk = np.zeros(3 * len(self.contacts), bool)
        for j, c in enumerate(self.contacts):
            fk[3 * j + 1] = not c.stuck
        if self._C_w is None:
            self._C_w = self.compliance_w()
        self.ws = WorkingSystem.in_frames(self._C_w, frames, fk)
        self._frames = frames

    def _thresholds(self) -> None:
        order = sorted(range(len(self.contacts)), key=lambda j: self.contacts[j].s)
        L = self.needle.length
        for k, j in enumerate(order):
            c = self.contacts[j]
            if c.puncture:
                c.threshold = float(self.puncture[c.region])
                continue
            nxt = self.contacts[order[k + 1]].s if k + 1 < len(order) else L
            c.threshold = float(self.friction[c.region]) * max(nxt - c.s, 0.0)

    def _maybe_add(self, tip: np.ndarray, events: list) -> None:
        near = self._nearest_tip_contact()
        u_ref = np.zeros(3) if near is None else self._contact_displacement(near)
        e, _ = self.locate(tip - u_ref, near=self.tip_element)
        if e < 0:
            if self.tip_element >= 0:
                events.append("tip left the tissue")
            self.tip_element, self.tip_region = -1, -1
            return
        if e == self.tip_element:
            return
        self.tip_element = e
        reg = int(self.region[e])
        punct = reg != self.tip_region  # crossing into another region (or into the tissue): a puncture
        in_contact = {c.node for c in self.contacts}
        corners = [int(v) for v in self.tets[e]]
        if in_contact.intersection(corners) and not punct:
            return  # the element is already coupled to the needle
        cand = [v for v in corners if self._stored[v] and v not in in_contact]
        if not cand:
            self.tip_region = reg
            events.append(f"element {e} has no stored K^-1 column; not coupled")
            return
        u_c = self.displacements(cand)
        base_pts = self.nominal if self.remesh == "exact" else self.points
        d = np.linalg.norm(base_pts[cand] + u_c - tip, axis=1)
        k = int(np.argmin(d))
        node = cand[k]
        rest = tip - u_c[k]
        moved = float(np.linalg.norm(rest - base_pts[node]))
        remeshed = False
        if self.remesh == "exact":
            t0 = time.perf_counter()
            remeshed = self._move_node(node, rest)
            self.remesh_seconds.append(time.perf_counter() - t0)
            if not remeshed:
                events.append(f"node {node} could not be moved (fixed, or a tet would invert): relocated instead")
        c = Contact(node=node, rest=rest, s=self.needle.length, stuck=True, region=reg, puncture=punct,
                    relocation=0.0 if remeshed else moved, remeshed=remeshed)
        self.contacts.append(c)
        self.tip_region = reg
        events.append(f"added {node} {self.region_names[reg]}" + (" (puncture)" if punct else ""))
        self.ws, self._C_w, self._Xw = None, None, None  # the contact set changed: rebuild KW

    def _nearest_tip_contact(self) -> int | None:
        if not self.contacts:
            return None
        return int(np.argmax([c.s for c in self.contacts]))

    def _contact_displacement(self, j: int) -> np.ndarray:
        c = self.contacts[j]
        return self._last_pos[j] - c.rest if j < len(self._last_pos) else np.zeros(3)

    # ------------------------------------------------------------------ the step
    def step(self, base: np.ndarray, rotation: np.ndarray | None = None, *, nodes=None, depth: float = float("nan")) -> StepResult:
        """One iteration for the needle base at ``base`` (3,) mm with ``rotation`` (3, 3) needle -> scene."""
        R = np.eye(3) if rotation is None else np.asarray(rotation, float)
        base = np.asarray(base, float)
        events: list[str] = []
        knots = self._knots(base, R)
        tip = knots[-1]
        axis = R[:, 2]
        if self._base_prev is not None:
            v = float(np.dot(base - self._base_prev, axis))
            new_dir = 0.0 if abs(v) <= tol.sim_still else math.copysign(1.0, v)
        else:
            new_dir = 0.0
        reversed_ = new_dir != 0.0 and self.direction != 0.0 and new_dir != self.direction
        if new_dir != 0.0:
            self.direction = new_dir
        self._base_prev = base.copy()
        if not self.contacts and self.direction >= 0:
            self._prefetch(tip, axis)
        if self.direction >= 0:  # retracting, the tip goes back through elements it has cut: nothing to add
            self._maybe_add(tip, events)
        switches = 0
        change = 0.0
        iterations = self.coupling_iterations if self.coupling == "damped" else 1
        for it in range(iterations):
            before = self.u_hat.copy()
            switches += self._solve_contacts(base, R, reversed_ and it == 0, events)
            if self.coupling == "damped":
                self._deflect(R)
            change = float(np.abs(self.u_hat - before).max())
        self._release(events)
        self.steps += 1
        fs = self._forces_scene()
        if self.needle_strain == "quadratic":
            self._quadratic_correction(R, events)
        knots = self._knots(base, R)
        kf = self.needle.distribute(np.array([c.s for c in self.contacts]), (-fs) @ R) if self.contacts else np.zeros((self.needle.sections + 1, 3))
        kf_scene = kf @ R.T
        force = kf_scene.sum(axis=0)
        torque = _cross(knots - base, kf_scene).sum(axis=0)
        disp = self.displacements(nodes) if nodes is not None else None
        return StepResult(depth=depth, tip=knots[-1].copy(), force=force, torque=torque, knots=knots,
                          nodes=np.array([c.node for c in self.contacts], np.int64),
                          stuck=np.array([c.stuck for c in self.contacts], bool),
                          positions=self._last_pos.copy(), forces=fs, displacements=disp, events=events,
                          relocation=max((c.relocation for c in self.contacts), default=0.0),
                          coupling_change=change, switches=switches)

    def _solve_contacts(self, base: np.ndarray, R: np.ndarray, reversed_: bool, events: list) -> int:
        w = len(self.contacts)
        if w == 0:
            self._f_local = np.zeros(0)
            self._last_pos = np.zeros((0, 3))
            return 0
        s = np.array([c.s for c in self.contacts])
        P, T = self.needle.interpolate(self._knots(base, R), s)
        frames = _frames(T, R[:, 0])
        if self.ws is None or self._frames is None or len(self._frames) != w or \
                np.max(np.abs(frames - self._frames)) > tol.frame_update:
            self._rebuild(frames)
        switches = 0
        if reversed_:  # Alg. 5.3 line 7: the motion changed direction -> slipping nodes stick
            for j, c in enumerate(self.contacts):
                if not c.stuck:
                    c.stuck = True
                    self.ws.switch(3 * j + 1)
                    switches += 1
        self._thresholds()
        rest = np.array([c.rest for c in self.contacts])
        for _ in range(tol.sim_state_passes):
            slip_force = np.array([0.0 if c.stuck else c.slip_sign * c.threshold for c in self.contacts])
            if self.needle_kind == "flexible" and self.coupling == "implicit":
                self.u_hat = self._coupled_deflection(base, R, s, frames, rest, slip_force)
                P, _ = self.needle.interpolate(self._knots(base, R), s)
            u_target = np.einsum("wji,wj->wi", frames, P - rest)  # local frame
            y = u_target.copy()
            fk = np.array([not c.stuck for c in self.contacts])
            y[fk, 1] = slip_force[fk]
            x = self.ws.solve(y.ravel()).reshape(w, 3)
            changed = False
            for j, c in enumerate(self.contacts):
                if c.stuck and abs(x[j, 1]) > c.threshold:
                    c.stuck = False
                    # kinetic friction drags the tissue the way the needle moves (relative to it)
                    c.slip_sign = self.direction if self.direction != 0.0 else math.copysign(1.0, x[j, 1])
                    if c.puncture:
                        events.append(f"punctured {self.region_names[c.region]} at {x[j, 1]:.3f} N")
                        c.puncture = False
                        self._thresholds()
                    self.ws.switch(3 * j + 1)
                    switches += 1
                    changed = True
            if not changed:
                break
        f_local = x.copy()
        u_local = u_target.copy()
        for j, c in enumerate(self.contacts):
            if not c.stuck:
                f_local[j, 1] = y[j, 1]
                u_local[j, 1] = x[j, 1]
        if not np.all(np.isfinite(f_local)):
            raise FemError("the working system gave non-finite forces", hint="report this bundle and needle pose")
        self._f_local = f_local.ravel()
        pos = rest + np.einsum("wij,wj->wi", frames, u_local)
        for j, c in enumerate(self.contacts):
            if not c.stuck:  # the node slid along the shaft: its arclength follows
                c.s = float(c.s + np.dot(T[j], pos[j] - P[j]))
                if self.direction >= 0 and c.s > self.needle.length:
                    c.s = self.needle.length  # advancing, the tip holds what is ahead of it
        self._last_pos = pos
        return switches

    def _coupled_deflection(self, base, R, s, frames, rest, slip_force) -> np.ndarray:
        """Needle knot deflection (s + 1, 3), needle frame, solved together with the tissue forces.

        For fixed stick/slip states everything is linear: the contact points are P = P0 + R G u (G: the
        knots-to-contact interpolation), the tissue answers f = S (P - rest) + f0 (S from KW's
        displacement-known block in the local frames, f0 the slipping nodes' friction), and the needle
        u = C_n G^T R^T (-f).  So (I + H Q G) u = -H q0 with H = C_n G^T, Q = R^T S R; solved in the
        contact space by Woodbury (3w unknowns instead of 3 x knots).
        """
        w = len(s)
        nd = self.needle
        h = nd.length / nd.sections
        i = np.minimum((np.clip(s, 0, nd.length) // h).astype(int), nd.sections - 1)
        t = (np.clip(s, 0, nd.length) - i * h) / h
        G = np.zeros((w, 3, nd.sections + 1, 3))  # knot 0 (the clamped base) is dropped below
        jj = np.arange(w)
        for d in range(3):
            G[jj, d, i, d] += 1 - t
            G[jj, d, i + 1, d] += t
        G = G[:, :, 1:, :].reshape(3 * w, 3 * nd.sections)
        fk = np.zeros(3 * w, bool)
        fk[1::3] = slip_force != 0.0
        fk[1::3] |= np.array([not c.stuck for c in self.contacts])
        KW = self.ws.KW
        D = ~fk
        S_loc = np.zeros((3 * w, 3 * w))
        S_loc[np.ix_(D, D)] = KW[np.ix_(D, D)]
        yF = np.zeros(3 * w)
        yF[1::3] = slip_force
        f0_loc = np.zeros(3 * w)
        f0_loc[D] = KW[np.ix_(D, fk)] @ yF[fk]
        f0_loc[fk] = yF[fk]
        BR = np.einsum("ab,wac->wbc", R, frames)  # local -> needle frame, per node (R^T B_j)
        Bn = np.zeros((w, 3, w, 3))
        Bn[jj, :, jj, :] = BR
        Bn = Bn.reshape(3 * w, 3 * w)
        Q = Bn @ S_loc @ Bn.T
        P0 = base + np.outer(s, R[:, 2])  # straight needle
        q0 = Q @ ((P0 - rest) @ R).ravel() + Bn @ f0_loc
        H = nd.C @ G.T
        rhs = self._delta - H @ q0  # the quadratic needle's correction (zero when linear) rides along
        M = Q @ G
        z = np.linalg.solve(np.eye(3 * w) + M @ H, M @ rhs)
        u = np.zeros((nd.sections + 1, 3))
        u[1:] = (rhs - H @ z).reshape(-1, 3)
        if not np.all(np.isfinite(u)):
            raise FemError("the coupled needle-tissue system is singular for the current contact states",
                           hint="report this bundle and needle pose")
        return u

    def _quadratic_correction(self, R: np.ndarray, events: list) -> None:
        """Update the knot correction (quadratic minus linear needle) for this step's needle forces."""
        nd = self.needle
        if not self.contacts:
            self._delta[:], self._u_nl = 0.0, None
            return
        kf = nd.distribute(np.array([c.s for c in self.contacts]), (-self._forces_scene()) @ R)
        knots_q, u_nl, info = nd.deflect_newton(kf, self._u_nl)
        if not info["converged"]:
            events.append(f"quadratic needle did not converge ({info['reason']}): linear needle this step")
            self._delta[:], self._u_nl = 0.0, None
            return
        self._u_nl = u_nl
        self._delta = (knots_q[1:] - nd.deflect(kf)[1:]).ravel()

    def _deflect(self, R: np.ndarray) -> float:
        if self.needle_kind == "rigid":
            return 0.0
        if not self.contacts:  # nothing loads the needle: it springs back (damped)
            delta = -self.gain * self.u_hat
            self.u_hat += delta
            return float(np.abs(delta).max())
        fs = self._forces_scene()
        s = np.array([c.s for c in self.contacts])
        kf = self.needle.distribute(s, (-fs) @ R)  # needle frame
        target = self.needle.deflect(kf)
        delta = self.gain * (target - self.u_hat)
        self.u_hat += delta
        if not np.all(np.isfinite(self.u_hat)) or np.abs(self.u_hat).max() > tol.needle_diverged * self.needle.length:
            raise FemError(f"the damped needle-tissue coupling diverged (needle_gain {self.gain}: deflection "
                           f"{np.abs(self.u_hat).max():.3g} mm on a {self.needle.length:g} mm needle)",
                           hint="lower needle_gain, or use coupling='implicit' (stable for any gain)")
        return float(np.abs(delta).max())

    def _release(self, events: list) -> None:
        keep = []
        for j, c in enumerate(self.contacts):
            if self.direction < 0 and c.s > self.needle.length + tol.sim_release and not c.stuck:
                events.append(f"released {c.node}")
            else:
                keep.append(j)
        if len(keep) != len(self.contacts):
            self.contacts = [self.contacts[j] for j in keep]
            self._f_local = self._f_local.reshape(-1, 3)[keep].ravel()
            self._last_pos = self._last_pos[keep]
            self._frames = self._frames[keep] if self._frames is not None else None
            self.ws, self._C_w, self._Xw = None, None, None

    # ------------------------------------------------------------------ convenience
    def insert(self, hole: str, depth: float, speed: float = 1.0, *, start: float = 0.0, nodes=None):
        """Straight insertion through ``hole`` from tip depth ``start`` to ``depth`` (mm), ``speed`` mm per step.
        Yields a :class:`StepResult` per step."""
        if speed <= 0:
            raise ConfigError(f"speed must be > 0 mm/step (got {speed})")
        n = max(1, int(math.ceil((depth - start) / speed - 1e-9)))
        for d in np.linspace(start, depth, n + 1)[1:]:
            base, R = self.pose(hole, float(d))
            yield self.step(base, R, nodes=nodes, depth=float(d))
