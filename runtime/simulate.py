"""Quasi-static needle insertion into a bundle's tissue model (thesis ch. 2 and 5.5).

One call of :meth:`Simulator.step` is one iteration of the thesis's loop (Fig. 5.2): locate the
needle from its base pose and last deflection; add a contact node if the tip entered a new element;
service every contact node's stick/slip automaton (Alg. 5.3) with the rank-one boundary-condition
switch; solve the condensed working system together with the needle's deflection (implicit coupling,
or the thesis's damped update, 2.7); project the contact forces onto the needle knots (2.32);
integrate them into the base force and torque (2.33-2.34).

Frames and units: everything is in the scene frame (mm, N) unless a name says otherwise.  The
needle frame has its base at the origin and the shaft along +z; ``rotation`` maps needle-frame
vectors to the scene frame.  Each contact node's local frame has its columns (x, y, z) = (lateral,
shaft tangent, lateral), y along the shaft as in the thesis (Fig. 2.2).

Choices where the thesis leaves room (see README, *Simulation*):

* **Contact points with a footprint** (default, ``contact="footprint"``): the thesis puts each contact
  force on one mesh node, a point load, whose compliance grows without bound as the mesh is refined.
  Here a contact point joins where the tip is (its nominal image, so no node is moved) every
  ``footprint_spacing`` mm of insertion and at every region crossing, and its force is spread over
  the tissue as a Gaussian of width ``footprint_sigma`` mm (:mod:`brachyprep.runtime.footprint`):
  the compliance the needle feels, and the contact set, do not depend on the mesh.  Its rest
  position is set so that the footprint's current displacement is unchanged: no force jump.
  ``contact="node"`` is the thesis's scheme, below.
* **Contact node added when the tip enters a new element** (2.5, ``contact="node"``) by *node relocation*: the new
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
* **Needle coupling** (:mod:`brachyprep.runtime.coupling`): by default ("implicit") the needle
  deflection and the tissue forces are solved together, exactly, for the step's stick/slip states.
  ``coupling="damped"`` is the thesis's scheme: the tissue forces of this step deflect the needle for
  the next step, with the damping gain ``needle_gain`` (the thesis's velocity gain,
  u_i = u_{i-1} + k (u* - u_{i-1})); ``coupling_iterations`` > 1 repeats the solve within a step, and
  the step reports the change of the needle deflection in its last iteration (``coupling_change``, mm)
  so convergence is visible.

The code is split along these seams: this module steps (poses, locating, the loop of Fig. 5.2);
:mod:`brachyprep.runtime.contact` holds the contact set and its stick/slip automaton,
:mod:`brachyprep.runtime.coupling` the needle-tissue coupling, :mod:`brachyprep.runtime.remesh` the
exact remeshing option.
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
from brachyprep.runtime.contact import Contact, _ContactSet, _cross
from brachyprep.runtime.coupling import _NeedleCoupling
from brachyprep.runtime.errors import ConfigError
from brachyprep.runtime.footprint import Footprint, FootprintIntegrator, PathFootprints
from brachyprep.runtime.geometry import vertical_chord, weights
from brachyprep.runtime.needle import NeedleModel, needle_diameter
from brachyprep.runtime.remesh import _ExactRemeshing
from brachyprep.runtime.tolerances import tol
from brachyprep.runtime.working import WorkingSystem

__all__ = ["Simulator", "StepResult", "Contact", "FOOTPRINT_SIGMA", "FOOTPRINT_SPACING"]

#: Default width (mm, the Gaussian's sigma) of a contact point's footprint, and the insertion (mm)
#: between contact points: see docs/runtime.md, *Contact footprint*, for how they were chosen.
FOOTPRINT_SIGMA = 3.0
FOOTPRINT_SPACING = 5.0

log = logging.getLogger(__name__)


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
    footprint_lost : largest share of a current contact point's footprint load that fell outside the
    stored K^-1 columns (and was given to the rest of its footprint); 0 for node contacts.
    seconds : the step's own time; over_budget : it took longer than the ``budget`` it was given.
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
    footprint_lost: float = 0.0
    seconds: float = 0.0
    over_budget: bool = False

    @property
    def axial_force(self) -> float:
        """Resistance to insertion, N: minus the base force along the needle's nominal axis (+z)."""
        return float(-self.force[2])


class Simulator(_ContactSet, _NeedleCoupling, _ExactRemeshing):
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
    contact : "footprint" (default: contact points whose force is spread over a Gaussian footprint, the
        compliance independent of the mesh) or "node" (the thesis's: each force on one mesh node).
    footprint_sigma, footprint_spacing : the footprint's width (mm, Gaussian sigma) and the insertion
        (mm) between contact points (``contact="footprint"``).
    needle_strain : "linear" (default) or "quadratic": the needle's Green-Lagrange strain (2.30).  Each
        step then adds to the linear coupled solve the needle's nonlinear correction under the last
        step's forces (Newton on the needle mesh, warm-started: ~0.1-0.3 s per step, an offline
        option); where that does not converge the step says so and stays linear.
    tip_location : "deformed" (default: the tet whose deformed image holds the tip, and the tip's nominal
        image by that tet's basis functions, thesis 2.5 and Alg. 4.2-4.3) or "contact" (the tip less the
        displacement of the contact nearest it, the earlier estimate; ``tip_location_shift`` says how far apart).
    """

    def __init__(
        self,
        bundle: str | Path | Bundle,
        *,
        needle: str = "flexible",
        coupling: str = "implicit",
        needle_gain: float = 0.5,
        coupling_iterations: int = 1,
        remesh: str = "relocate",
        contact: str = "footprint",
        footprint_sigma: float = FOOTPRINT_SIGMA,
        footprint_spacing: float = FOOTPRINT_SPACING,
        needle_strain: str = "linear",
        needle_model: NeedleModel | None = None,
        tip_location: str = "deformed",
    ):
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
        if contact not in ("footprint", "node"):
            raise ConfigError(f"contact must be 'footprint' or 'node' (got {contact!r})")
        if remesh == "exact" and contact != "node":
            raise ConfigError(
                "remesh='exact' moves contact nodes in the mesh: it needs contact='node'",
                hint="use contact='node' (brachyprep simulate --contact node), or remesh='relocate'",
            )
        if not footprint_sigma > 0 or not footprint_spacing > 0:
            raise ConfigError(
                f"footprint_sigma and footprint_spacing must be > 0 mm (got {footprint_sigma}, {footprint_spacing})",
                hint=f"give a positive width (brachyprep simulate --footprint MM; default {FOOTPRINT_SIGMA:g} mm)",
            )
        if tip_location not in ("deformed", "contact"):
            raise ConfigError(f"tip_location must be 'deformed' or 'contact' (got {tip_location!r})")
        self.tip_location = tip_location
        self.contact = contact
        self.sigma = float(footprint_sigma)
        self.spacing = float(footprint_spacing)
        b = self.bundle
        self.points = b.points
        self.tets = b.tets
        self.region = b.region
        self.region_names = b.region_names
        self.friction = b.read("/regions/friction_per_mm").astype(float)
        self.puncture = b.read("/regions/puncture_force").astype(float)
        self.box = b.read("/mesh/box")
        self._max_depth: dict[str, float] = {}  # hole -> deepest tip depth in the tissue (max_depth)
        na = b.attrs("/needle")
        self.needle_kind = needle
        self.needle = needle_model or NeedleModel.build(
            length=float(na["length"]),
            diameter=needle_diameter(int(na["gauge"])),
            youngs_modulus=float(na["youngs_modulus"]),
            poissons_ratio=float(na["poissons_ratio"]),
            sections=int(na["sections"]),
        )
        self._knot_nominal = np.zeros((self.needle.sections + 1, 3))  # the straight needle, needle frame
        self._knot_nominal[:, 2] = self.needle.knot_z
        self.gain = float(needle_gain)
        self.coupling_iterations = int(coupling_iterations)
        b.dataset("/fem/kinv/block")  # checked whole now (streamed), so a damaged K^-1 stops us before step 1
        stored = b.kinv_nodes()
        self._col = {int(v): j for j, v in enumerate(stored)}
        self._stored = np.zeros(len(self.points), bool)
        self._stored[stored] = True
        self._rows: dict[int, np.ndarray] = {}  # node -> its (3, 3c) rows of the stored K^-1 block
        self._prefetched: list[tuple[np.ndarray, np.ndarray]] = []  # (point, axis) of the lines read (_prefetch)
        self._block: np.ndarray | None = None
        self.nominal: np.ndarray = self.points  # remesh "exact": the nominal mesh as moved (set in reset)
        self._prepare_tube(stored)
        # the contact footprints' quadrature (node contacts have none: no tree to build at start-up)
        self._integrator = FootprintIntegrator(self.points, self.tets) if contact == "footprint" else None
        self._paths: dict[str, PathFootprints] = {}  # hole -> its footprints, precomputed (prepare)
        self._entry_hint = -1  # the tet at the prepared hole's entry (prepare), where the first search starts
        #: footprints integrated in the loop because no prepared path served them (off the path, or none)
        self.footprints_integrated = 0
        #: points that joined with the footprint and row made in an earlier step (contact._look_ahead)
        self.footprints_ahead = 0
        self._ahead_seconds = 0.0  # what the last look-ahead took (a step under budget waits when it would not fit)
        fixed = b.read("/fem/fixed_nodes")
        self._fixed = np.zeros(len(self.points), bool)  # corner nodes held (their load goes to the support)
        self._fixed[fixed[fixed < len(self.points)]] = True
        self.element = b.element  # bundles before 1.2.0: tet4
        self.n_fe = len(self.points) if self.element != "tet10" else int(b.tets10.max()) + 1  # corners (+ edge nodes)
        if remesh == "exact":
            if self.element != "tet4":
                raise ConfigError(
                    f"remesh='exact' updates K element by element, and this bundle's K is {self.element!r} "
                    "(it couples second-ring nodes)",
                    hint="use remesh='relocate', or build with kinv.element = \"tet4\"",
                )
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
        self._node_el = (
            self.bundle.read("/mesh/node_elements/indptr"),
            self.bundle.read("/mesh/node_elements/indices"),
        )
        self._rings: dict[int, np.ndarray] = {}

    def _footprint(self, x: np.ndarray) -> Footprint | None:
        """The footprint weights of a contact point at nominal position x (3,) mm over the stored nodes;
        None if none of its load falls on a node with stored K^-1 columns."""
        W, m_in = self._raw_weights(x)
        if m_in <= 0:
            return None
        W /= m_in  # the share outside the tissue carries no load
        unstored = (W > 0) & ~self._stored & ~self._fixed
        lost = float(W[unstored].sum())
        W[unstored] = 0.0
        if W.sum() <= 0:
            return None
        W /= W.sum()  # the lost share goes to the rest of the footprint
        W[self._fixed] = 0.0  # the fixed nodes' share goes to the support
        nodes = np.flatnonzero(W > 0)
        if nodes.size == 0:
            return None
        cols = np.array([self._col[int(v)] for v in nodes], np.int64)
        return Footprint(nodes=nodes, weights=W[nodes], lost=lost, outside=1.0 - m_in, cols=cols)

    def _raw_weights(self, x: np.ndarray) -> tuple[np.ndarray, float]:
        """A footprint's weights at x (3,) mm over all corner nodes and their sum: from a prepared path
        (:meth:`prepare`) when x is near it, else integrated (counted in ``footprints_integrated``)."""
        for path in self._paths.values():
            got = path.weights(x)
            if got is not None:
                return got
        assert self._integrator is not None  # only footprint contacts add points
        self.footprints_integrated += 1
        return self._integrator.weights(x, self.sigma)

    def prepare(self, hole: str) -> float:
        """Get ready for insertions through ``hole`` before the loop starts; returns the seconds it took.

        Reads, in one go, the K^-1 rows of the stored nodes around the hole's straight path (within
        ``tol.sim_prefetch_radius`` plus the footprint's reach), and precomputes the contact footprints
        along it (:class:`~brachyprep.runtime.footprint.PathFootprints`: weights and their gradient every
        ``tol.footprint_lattice`` sigma), so that neither the first contact nor a later one reads the
        bundle or integrates in the loop (on the sample: a contact point joins in ~0.1 ms instead of
        ~5 ms, and the first contact no longer reads ~10 MB).  :meth:`insert` calls it; a device loop
        calls it when the hole is chosen.  A point the path does not serve (the needle steered more than
        ``tol.footprint_taylor`` sigma off it) is integrated in the loop, and counted in
        ``footprints_integrated``.
        """
        t0 = time.perf_counter()
        base, R = self.pose(hole, 0.0)
        entry = base + self.needle.length * R[:, 2]  # the tip on the entry face
        self._prefetch(entry, R[:, 2])
        # the tet the tip enters first: where the first contact's search starts (not the whole tube)
        first = entry + tol.sim_entry_probe * R[:, 2]
        self._entry_hint, _ = self.locate(first)
        if self._entry_hint >= 0:
            self._ring(self._entry_hint)
        key = str(hole).strip()
        if self.contact == "footprint" and key not in self._paths:
            assert self._integrator is not None
            path = PathFootprints.along(self._integrator, entry, R[:, 2], self.max_depth(hole), self.sigma)
            self._paths[key] = path
            # and every stored node a footprint on the path can reach (a coarse tet reaches past the radius)
            self._read_rows(np.unique(np.concatenate(path.nodes)))
        if self.contact == "footprint" and not self.contacts and self._entry_hint >= 0:
            self._look_ahead_at(first)  # the entry point, made now: the first step at haptic rates uses it
        return time.perf_counter() - t0

    def _ring(self, e: int) -> np.ndarray:
        """Tube positions of tet e and the tube tets sharing a node with it (cached)."""
        if e not in self._rings:
            ptr, idx = self._node_el
            around = np.unique(np.concatenate([idx[ptr[v] : ptr[v + 1]] for v in self.tets[e]]))
            pos = self._tube_pos[around]
            self._rings[e] = np.concatenate([[self._tube_pos[e]], pos[(pos >= 0) & (around != e)]])
        return self._rings[e]

    def nominal_points(self) -> np.ndarray:
        """(N, 3) the nominal finite-element nodes as the simulation uses them (mm): remeshed nodes moved
        ("exact"), or the current contact nodes at their relocated rest positions ("relocate"); with a
        10-node bundle the edge nodes follow (N = corners + edge nodes).  TRUS synthesis maps pixels
        through this mesh."""
        if self.remesh == "exact":
            return self.nominal
        P = self.bundle.fe_points.copy()
        for c in self.contacts:
            if c.footprint is None:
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
        self._load_map: tuple[np.ndarray, np.ndarray] | None = None  # see _loads
        self._last_added: np.ndarray | None = None  # footprint: nominal position of the last point added
        self._ahead: Contact | None = None  # footprint: the next point, made ahead (contact._look_ahead)
        self._deadline: float | None = None  # this step's budget ends (perf_counter seconds), or None
        self._ahead_due: np.ndarray | None = None  # the tip image a look-ahead is due from (this step)
        self._ahead_cross: Contact | None = None  # footprint: the point of a predicted region crossing
        self._cross_due: np.ndarray | None = None  # where a crossing's point is due to be made (this step)
        self._image_motion = np.zeros(3)  # the tip image's motion over the last step, mm
        if self.remesh == "exact":
            if not np.array_equal(self.nominal, self.points):
                self._init_exact()  # back to the bundle's mesh and its K
                self._prepare_tube(self.bundle.kinv_nodes())
                self._stored[:] = True
            self.nominal = self.points.copy()
        self._frames: np.ndarray | None = None
        self._f_local = np.zeros(0)
        self.tip_element = -1
        self.tip_region = -1
        self._tip_image: np.ndarray | None = None  # the tip's nominal image at the last step, and the tip
        self._tip_prev = np.zeros(3)
        self._g_step: tuple[int, np.ndarray] | None = None  # (step, the contact forces on the stored columns)
        self._lc: tuple | None = None  # (the load map, its loaded nodes' stored-column dofs)
        self._edge_block: np.ndarray | None = None  # tet10: the block's edge-node rows (keep_block), F order
        #: the largest distance (mm) between the tip's nominal image found in the deformed mesh and the
        #: earlier estimate (tip less the nearest contact's displacement), over the steps since reset
        self.tip_location_shift = 0.0
        self._base_prev: np.ndarray | None = None
        self._rotation_prev: np.ndarray | None = None
        self.direction = 0.0
        self.steps = 0
        self._last_pos = np.zeros((0, 3))

    # ------------------------------------------------------------------ poses
    def hole_xy(self, hole: str) -> np.ndarray:
        """(2,) scene x, y of a template hole (e.g. ``"D4"``, ``"c3.5"``), mm."""
        names = [str(n) for n in self.bundle.read("/template/hole_names")]
        key = str(hole).strip()
        if key not in names:
            raise ConfigError(
                f"template hole '{hole}' is not in this bundle's template",
                hint="holes over the target: "
                f"{' '.join(str(h) for h in self.bundle.read('/template/holes_over_target'))}",
            )
        return self.bundle.read("/template/hole_xy")[names.index(key)]

    def max_depth(self, hole: str) -> float:
        """The deepest tip depth (mm past the entry face) at which a straight path through ``hole`` is still
        in the tissue; ConfigError if the path misses the tissue altogether.  Computed once per hole."""
        key = str(hole).strip()
        if key not in self._max_depth:
            xy = self.hole_xy(hole)
            chord = vertical_chord(self.points, self.tets, xy)
            if chord is None:
                raise ConfigError(
                    f"template hole '{hole}' at x, y = {xy[0]:.1f}, {xy[1]:.1f} mm: its path misses the tissue",
                    hint=f"holes over the target: {' '.join(self.holes_over_target)}",
                )
            self._max_depth[key] = chord[1] - float(self.box[0, 2])
        return self._max_depth[key]

    @property
    def holes_over_target(self) -> list[str]:
        return [str(h) for h in self.bundle.read("/template/holes_over_target")]

    def check_path(self, hole: str, depth: float) -> list[str]:
        """Refuse (ConfigError) a depth beyond the tissue along ``hole``'s path, naming the maximum; return
        warnings (a hole not over the target)."""
        deepest = self.max_depth(hole)
        if depth > deepest + tol.sim_depth_slack:
            raise ConfigError(
                f"depth {depth:g} mm through hole '{hole}': the path leaves the tissue at {deepest:.2f} mm",
                hint=f"insert at most {deepest:.2f} mm (the mesh ends there; forces beyond it mean nothing)",
            )
        warnings = []
        if str(hole).strip() not in self.holes_over_target:
            if int(self.bundle.attrs("/template").get("planned_holes", 0)):
                warnings.append(
                    f"hole '{hole}' is not one of the planned holes this bundle was built for (template.holes): "
                    f"its contacts find no stored K^-1 columns (planned: {' '.join(self.holes_over_target)})"
                )
            else:
                warnings.append(
                    f"hole '{hole}' is not over the target: its path may miss it (holes over the target: "
                    f"{' '.join(self.holes_over_target)})"
                )
        return warnings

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
                self._rows[node] = self._block[3 * node : 3 * node + 3]
            else:
                ds = self.bundle.dataset("/fem/kinv/block")
                self._rows[node] = np.asarray(ds[3 * node : 3 * node + 3, :], dtype=np.float64)
        return self._rows[node]

    def _prefetch(self, point: np.ndarray, axis: np.ndarray) -> None:
        """Read, in one go, the K^-1 rows of the stored nodes within ``tol.sim_prefetch_radius`` of the
        needle line (so adding contact nodes later is a cache hit, not an HDF5 read in the loop)."""
        if self._block is not None or self.remesh == "exact":
            return
        for p0, a0 in self._prefetched:  # the line is one read already (prepare): nothing to do in the loop
            rel0 = point - p0
            if (
                abs(float(axis @ a0)) >= 1.0 - tol.sim_prefetch_turn
                and float(np.linalg.norm(rel0 - (rel0 @ a0) * a0)) <= tol.sim_prefetch_offset
            ):
                return
        stored = np.flatnonzero(self._stored)
        rel = self.points[stored] - point
        d = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
        radius = tol.sim_prefetch_radius + (tol.footprint_cutoff * self.sigma if self.contact == "footprint" else 0.0)
        near = np.zeros(len(self.points), bool)
        near[stored[d <= radius]] = True
        # and every corner of the tets around them: the tip is located in the deformed mesh by its tet's
        # corners' displacements (contact._locate_tip), whose rows need not be stored columns
        self._read_rows(np.unique(self.tets[near[self.tets].any(axis=1)]))
        self._prefetched.append((np.asarray(point, float).copy(), np.asarray(axis, float).copy()))

    def _read_rows(self, nodes: np.ndarray) -> None:
        """Read the K^-1 rows (over the stored columns) of those of ``nodes`` not read yet, in one go."""
        if self._block is not None or self.remesh == "exact":
            return
        want = sorted(int(v) for v in nodes if int(v) not in self._rows)
        if not want:
            return
        block = np.asarray(self.bundle.dataset("/fem/kinv/block")[fem.node_dofs(want), :], dtype=np.float64)
        for k, v in enumerate(want):
            self._rows[v] = block[3 * k : 3 * k + 3]

    def _cols(self, nodes) -> np.ndarray:
        return fem.node_dofs([self._col[int(n)] for n in nodes])

    def _loads(self) -> tuple[np.ndarray, np.ndarray]:
        """The nodes the contact forces act on (m,) and the map (3m, 3w) from the contact points' forces
        to those nodes' forces: the identity for node contacts, the footprint weights otherwise (its
        transpose maps the nodes' displacements to the points')."""
        if self._load_map is None:
            if self.contact == "node":
                nodes = np.array([c.node for c in self.contacts], np.int64)
                self._load_map = (nodes, np.eye(3 * len(nodes)))
            else:
                nodes = np.unique(np.concatenate([c.footprint.nodes for c in self.contacts]))
                M = np.zeros((len(nodes), len(self.contacts)))
                for j, c in enumerate(self.contacts):
                    M[np.searchsorted(nodes, c.footprint.nodes), j] = c.footprint.weights
                self._load_map = (nodes, np.kron(M, np.eye(3)))
        return self._load_map

    def _loaded_cols(self) -> np.ndarray:
        """The stored-column dofs (3m,) of the loaded nodes of :meth:`_loads`, cached with its map."""
        lm = self._loads()
        if self._lc is None or self._lc[0] is not lm:
            self._lc = (lm, self._cols(lm[0]))
        return self._lc[1]

    def compliance_w(self) -> np.ndarray:
        """(3w, 3w) condensed compliance of the contact points, scene frame, mm/N (thesis 2.2): of the
        contact nodes, or W K^-1 W^T over the footprints' nodes."""
        if self.remesh == "exact":
            C = self._exact_columns()[fem.node_dofs([c.node for c in self.contacts])]
            return 0.5 * (C + C.T)
        if self.contact == "node":
            cols = self._cols([c.node for c in self.contacts])
            return np.vstack([self._node_rows(c.node)[:, cols] for c in self.contacts])
        # footprints: C_pq = sum_a sum_b W_pa (K^-1)_ab W_qb, from each point's weighted K^-1 row (kept)
        loaded, M = self._loads()
        cols = self._loaded_cols()
        C = np.vstack([self._point_row(c)[:, cols] for c in self.contacts]) @ M
        return 0.5 * (C + C.T)

    def _corner_displacements(self, corners: np.ndarray) -> np.ndarray:
        """(k, 3) displacements (mm) of corner nodes under the current contact forces, from their K^-1 rows
        (read if not prefetched) and the forces scattered onto the stored columns once per step."""
        if self.remesh == "exact":
            return self.displacements(corners)
        if self._g_step is None or self._g_step[0] != self.steps:
            loaded, M = self._loads()
            g = np.zeros(3 * len(self._col))
            g[self._loaded_cols()] = M @ self._forces_scene().ravel()
            self._g_step = (self.steps, g)
        g = self._g_step[1]
        return np.stack([self._node_rows(int(v)) @ g for v in corners])

    def _point_displacement(self, c: Contact) -> np.ndarray:
        """(3,) the footprint-averaged displacement (mm) at contact c's footprint under the current forces."""
        if not self.contacts:
            return np.zeros(3)
        loaded, M = self._loads()
        return self._point_row(c)[:, self._loaded_cols()] @ (M @ self._forces_scene().ravel())

    def _point_row(self, c: Contact) -> np.ndarray:
        """(3, 3c) a footprint point's row of K^-1 over the stored columns: sum_a W_a (K^-1)_a (cached)."""
        if c.row is None:
            fp = c.footprint
            c.row = np.einsum("n,nij->ij", fp.weights, np.stack([self._node_rows(int(n)) for n in fp.nodes]))
        return c.row

    def keep_block(self) -> float:
        """Read the whole K^-1 block now and keep it, if it fits ``tol.sim_block_cache_bytes`` (a TRUS frame
        needs every node's displacement, and the first would read it), and with a 10-node bundle factorise
        its edge-node recovery and, if it fits ``tol.sim_field_bytes``, make the block's edge rows (the edge
        nodes' displacements under each stored column's unit load: one solve over all the columns, ~2 s
        on the sample's 753), so that a frame needs no sparse solve; returns the seconds it took.
        ``brachyprep simulate`` calls it before the loop when it writes TRUS frames."""
        t0 = time.perf_counter()
        self._kept_block()
        recover = self.bundle.edge_recovery()
        if (
            recover is not None
            and self._block is not None
            and self._edge_block is None
            and 3 * (self.n_fe - len(self.points)) * self._block.shape[1] * 8 <= tol.sim_field_bytes
        ):
            self._edge_block = recover.edges(self._block)
        return time.perf_counter() - t0

    def _kept_block(self) -> np.ndarray | None:
        """The whole K^-1 block, read once and kept if it fits ``tol.sim_block_cache_bytes``; else None."""
        if self._block is None:
            ds = self.bundle.dataset("/fem/kinv/block")
            if ds.size * 8 <= tol.sim_block_cache_bytes:
                self._block = np.asarray(ds[()], dtype=np.float64)
        return self._block

    def _block_columns(self, cols: np.ndarray) -> np.ndarray:
        """(3n, k) the stored block's columns ``cols`` read from the bundle (a block too big to keep)."""
        order = np.argsort(cols)  # h5py wants the columns sorted
        A = np.empty((3 * len(self.points), len(cols)))
        A[:, order] = self.bundle.dataset("/fem/kinv/block")[:, cols[order]]
        return A

    def _load_columns(self, c: Contact) -> tuple[np.ndarray, np.ndarray]:
        """Contact c's loaded stored-column dofs (3k,) and the map (3k, 3) from its force to theirs: its
        footprint's weights, or the identity on its node (as :meth:`_loads` maps them)."""
        if c.footprint is not None:
            nodes, W = c.footprint.nodes, np.kron(np.asarray(c.footprint.weights, float)[:, None], np.eye(3))
        else:
            nodes, W = np.array([c.node], np.int64), np.eye(3)
        return self._cols(nodes), W

    def _corner_response(self, G: np.ndarray) -> np.ndarray:
        """(3n, m) the corners' displacements under loads G (3c, m) on the stored columns: the whole kept
        block times G (a gather of the loaded columns first allocated a fresh (rows x columns) array,
        whose first touch cost more than the product: the sample's edge rows 4-30 ms against 4 ms), or
        just the loaded columns read from the bundle when the block is not kept."""
        if self._block is not None:
            return self._block @ G
        cols = np.flatnonzero(np.any(G != 0.0, axis=1))
        return self._block_columns(cols) @ G[cols]

    def _field(self, c: Contact) -> np.ndarray:
        """(3N, 3) contact point c's response field: every finite-element node's displacement (mm, scene
        frame) per unit force (N) on c along x, y, z, kept on c.  Its corners' are its loaded nodes' stored
        K^-1 columns weighted as the load map weights them (the footprint, or the node itself); with a
        10-node model its edge nodes' are the same columns of K^-1's edge rows (:meth:`keep_block`) or,
        where those are not kept, three edge recoveries (one sparse solve each)."""
        if c.field is None:
            cols, W = self._load_columns(c)
            G = np.zeros((3 * len(self._col), 3))
            G[cols] = W
            u = self._corner_response(G)
            if self.n_fe > len(self.points):
                if self._edge_block is not None:
                    ue = self._edge_block @ G
                else:
                    recover = self.bundle.edge_recovery()
                    assert recover is not None
                    ue = recover.edges(u)
                u = np.vstack([u, ue])
            c.field = np.ascontiguousarray(u)
        return c.field

    def _field_displacements(self, edges: bool = True) -> np.ndarray | None:
        """(N, 3) every finite-element node's displacement from the contact points' response fields
        (:meth:`_field`), or None where they do not apply (the exact remeshing's columns; fields that
        would not fit ``tol.sim_field_bytes``; a 10-node model whose edge rows are not kept and whose
        block is not either).

        With the edge rows kept (or a 4-node model) every point's field is made when first needed: a
        product with the block (and the edge rows), ~6 ms on the sample, once.  Without them a field
        costs three sparse solves, where a frame's displacements by the block took one: a point then
        gets its field in the second frame that sees it, and in its first frame its share (with the
        other new points') comes from one product with the block and one solve, so a frame costs at
        most one solve and a frame that follows another costs almost nothing (a CT patient's frames
        every step: 131 ms a frame each before).  A request for corners only (``edges=False``, e.g. the
        view's surfaces every move) takes the fields only where they are cheap: the block's product
        answers it without any solve."""
        if self.remesh == "exact":
            return None
        N = self.n_fe
        cheap = N == len(self.points) or self._edge_block is not None
        if 3 * N * 3 * len(self.contacts) * 8 > tol.sim_field_bytes or not (cheap or self._block is not None):
            return None
        if not cheap and not edges:
            return None
        f = self._forces_scene()
        u = np.zeros(3 * N)
        G = None
        for c, fc in zip(self.contacts, f, strict=True):
            c.frames += 1
            if c.field is not None or cheap or c.frames > 1:
                u += self._field(c) @ fc
                continue
            cols, W = self._load_columns(c)  # its first frame: gathered with the other new points'
            if G is None:
                G = np.zeros((3 * len(self._col), 1))
            G[cols, 0] += W @ fc
        if G is not None:
            uc = self._corner_response(G)
            recover = self.bundle.edge_recovery()
            assert recover is not None  # not cheap: a 10-node model
            u += np.concatenate([uc[:, 0], recover.edges(uc)[:, 0]])
        return u.reshape(-1, 3)

    def displacements(self, nodes=None) -> np.ndarray:
        """(m, 3) displacements (mm) of any finite-element nodes (default all N) for the current contact
        forces: u = (K^-1)_01 f_1 (2.2), reading only the K^-1 rows asked for.  Nodes 0..n-1 are the mesh
        nodes; with a 10-node bundle n..N-1 are its edge nodes, whose displacement is recovered exactly
        from all corners' (:class:`~brachyprep.runtime.bundle.EdgeRecovery`)."""
        every = nodes is None
        nodes = np.arange(self.n_fe) if nodes is None else np.asarray(nodes, np.int64).reshape(-1)
        if not self.contacts:
            return np.zeros((len(nodes), 3))
        n = len(self.points)
        if every or len(nodes) > tol.sim_row_read_nodes or nodes.max() >= n:
            u = self._field_displacements(edges=every or nodes.max() >= n)  # the points' fields: small products
            if u is not None:
                return u if every else u[nodes]
        if nodes.size and nodes.max() >= n:
            recover = self.bundle.edge_recovery()
            if recover is None:
                raise ConfigError(f"node {int(nodes.max())} is not a node of this bundle ({n} nodes)")
            return recover(self.displacements(np.arange(n)))[nodes]
        f = self._forces_scene().ravel()
        rows = fem.node_dofs(nodes)
        if self.remesh == "exact":
            return (self._exact_columns()[rows] @ f).reshape(-1, 3)
        loaded, M = self._loads()
        f = M @ f  # the forces on the loaded nodes
        cols = self._loaded_cols()
        if len(nodes) > tol.sim_row_read_nodes:
            B = self._kept_block()  # small enough: read once, keep
            if B is not None:
                if len(rows) * len(cols) * tol.sim_gather_cost > B.size:
                    g = np.zeros(B.shape[1])
                    np.add.at(g, cols, f)
                    return (B @ g)[rows].reshape(-1, 3)
                return (B[np.ix_(rows, cols)] @ f).reshape(-1, 3)
            return (self._block_columns(cols)[rows] @ f).reshape(-1, 3)  # too big to keep: the contact columns
        return np.vstack([self._node_rows(int(n))[:, cols] @ f for n in nodes]).reshape(-1, 3)

    # ------------------------------------------------------------------ geometry
    def locate(self, x: np.ndarray, near: int = -1) -> tuple[int, np.ndarray | None]:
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
        w = weights(self._tube_inv[among], self._tube_p0[among], x)
        worst = w.min(axis=1)
        i = int(np.argmax(worst))
        if worst[i] < -tol.sim_locate:
            return -1, None
        return int(self._tube[among][i]), w[i]

    # ------------------------------------------------------------------ the step
    def step(
        self,
        base: np.ndarray,
        rotation: np.ndarray | None = None,
        *,
        nodes=None,
        depth: float = float("nan"),
        budget: float | None = None,
    ) -> StepResult:
        """One iteration for the needle base at ``base`` (3,) mm with ``rotation`` (3, 3) needle -> scene.

        budget : seconds the step may take (a device loop's period less its own work), or None.  Work
        that can wait (making the next contact point's footprint and K^-1 row ahead of time) is done only
        while the step is inside it, else left to a later step; the result says how long the step took
        and whether it went over (what cannot wait: the solve, a contact the tip makes now).
        """
        t_start = time.perf_counter()
        self._deadline = None if budget is None else t_start + float(budget)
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
        # thesis 2.3: penetration/retraction stopped (no motion along the shaft) -> slipping nodes stick;
        # and while nothing moves at all (base and rotation unchanged) none breaks loose either
        stopped = self._base_prev is not None and new_dir == 0.0
        frozen = (
            stopped
            and float(np.linalg.norm(base - self._base_prev)) <= tol.sim_still
            and self._rotation_prev is not None
            and np.array_equal(R, self._rotation_prev)
        )
        if new_dir != 0.0:
            self.direction = new_dir
        self._base_prev = base.copy()
        self._rotation_prev = R.copy()
        if not self.contacts and self.direction >= 0:
            self._prefetch(tip, axis)
        if self.direction >= 0:  # retracting, the tip goes back through elements it has cut: nothing to add
            self._maybe_add(tip, events)
        switches = 0
        change = 0.0
        iterations = self.coupling_iterations if self.coupling == "damped" else 1
        for it in range(iterations):
            before = self.u_hat.copy()
            switches += self._solve_contacts(base, R, (reversed_ or stopped) and it == 0, events, frozen=frozen)
            if self.coupling == "damped":
                self._deflect(R)
            change = float(np.abs(self.u_hat - before).max())
        self._release(events)
        self.steps += 1
        fs = self._forces_scene()
        if self.needle_strain == "quadratic":
            self._quadratic_correction(R, events)
        knots = self._knots(base, R)
        kf = (
            self.needle.distribute(np.array([c.s for c in self.contacts]), (-fs) @ R)
            if self.contacts
            else np.zeros((self.needle.sections + 1, 3))
        )
        kf_scene = kf @ R.T
        force = kf_scene.sum(axis=0)
        torque = _cross(knots - base, kf_scene).sum(axis=0)
        disp = self.displacements(nodes) if nodes is not None else None
        if self._ahead_due is not None:  # work that can wait, last, within the budget (contact._look_ahead)
            x_due, self._ahead_due = self._ahead_due, None
            self._look_ahead(x_due)
        if self._cross_due is not None:  # and a predicted region crossing's point (contact._predict_crossing)
            x_due, self._cross_due = self._cross_due, None
            self._look_ahead_at(x_due)
        elapsed = time.perf_counter() - t_start
        return StepResult(
            depth=depth,
            tip=knots[-1].copy(),
            force=force,
            torque=torque,
            knots=knots,
            nodes=np.array([c.node for c in self.contacts], np.int64),
            stuck=np.array([c.stuck for c in self.contacts], bool),
            positions=self._last_pos.copy(),
            forces=fs,
            displacements=disp,
            events=events,
            relocation=max((c.relocation for c in self.contacts), default=0.0),
            coupling_change=change,
            switches=switches,
            footprint_lost=max((c.footprint.lost for c in self.contacts if c.footprint is not None), default=0.0),
            seconds=elapsed,
            over_budget=budget is not None and elapsed > budget,
        )

    # ------------------------------------------------------------------ convenience
    def insert(self, hole: str, depth: float, speed: float = 1.0, *, start: float = 0.0, nodes=None):
        """Straight insertion through ``hole`` from tip depth ``start`` to ``depth`` (mm), ``speed`` mm per step.
        Yields a :class:`StepResult` per step."""
        if speed <= 0:
            raise ConfigError(f"speed must be > 0 mm/step (got {speed})")
        self.check_path(hole, depth)
        self.prepare(hole)
        n = max(1, int(math.ceil((depth - start) / speed - 1e-9)))
        for d in np.linspace(start, depth, n + 1)[1:]:
            base, R = self.pose(hole, float(d))
            yield self.step(base, R, nodes=nodes, depth=float(d))
