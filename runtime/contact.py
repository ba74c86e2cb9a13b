"""The contact set of :class:`~brachyprep.runtime.simulate.Simulator`: contact nodes, their local frames and
the stick/slip automaton (thesis 2.2-2.4, Alg. 5.3).

A node joins when the tip enters a new element (2.5); each step every node's stuck/slipping state is
serviced with the rank-one boundary-condition switch of the working system (2.3, App. B); nodes behind
a retracting tip are released.  Written by hand: the automaton is the thesis's, specific to this model.
A mixin: it works on the simulator's own state.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from brachyprep.runtime.errors import FemError
from brachyprep.runtime.footprint import Footprint
from brachyprep.runtime.tolerances import tol
from brachyprep.runtime.working import WorkingSystem

if TYPE_CHECKING:  # the mixin works on the simulator's state
    from brachyprep.runtime.simulate import Simulator


@dataclass
class Contact:
    """A working node on the needle.

    node : tissue node id; rest : (3,) its rest position (mm; the nominal one unless relocated);
    s : arclength on the needle from the base (mm); stuck : stick/slip state; threshold : friction
    (or puncture) force, N; region : the region it was added in; puncture : threshold is the
    region's puncture force (the node holds the tip); slip_sign : +1/-1, direction of the friction
    force on the tissue along the shaft while slipping; relocation : how far its rest position was
    moved without updating K (mm; 0 when remeshed exactly); with a footprint, how far the point's
    footprint-averaged displacement, under the forces of the moment it joined, is from the one its rest
    position assumed (the no-force-jump condition's residual).  footprint : the weights that spread
    its force over the tissue (:mod:`brachyprep.runtime.footprint`), or None for a node contact
    (``node`` is then the tissue node it acts on; with a footprint, the node of largest weight).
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
    footprint: Footprint | None = None
    row: np.ndarray | None = None  # footprint: its K^-1 row over the stored columns (Simulator._point_row)
    field: np.ndarray | None = None  # (3N, 3) every FE node's displacement per unit force (Simulator._field)
    frames: int = 0  # how many every-node displacement requests (TRUS frames) saw it (Simulator._field_displacements)


def _frames(t: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """(w, 3, 3) right-handed local frames, columns (e1, t, e1 x t); e1 = ``lateral`` made orthogonal to
    each unit t (w, 3)."""
    e1 = lateral[None, :] - (t @ lateral)[:, None] * t
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return np.stack([e1, t, _cross(e1, t)], axis=2)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (m, 3) arrays (np.cross costs ~20 us per call at this size)."""
    return np.stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ],
        axis=1,
    )


def _barycentric3(D: np.ndarray, x: np.ndarray) -> np.ndarray | None:
    """(4,) barycentric weights of x (3,) in the tet with corners D (4, 3); None if it has no volume.
    Cramer's rule on Python floats: a 3 x 3 np.linalg.solve costs ~10 us, this ~2 us in the loop."""
    (x0, y0, z0), (ax, ay, az), (bx, by, bz), (cx, cy, cz) = D.tolist()
    ax, ay, az, bx, by, bz, cx, cy, cz = ax - x0, ay - y0, az - z0, bx - x0, by - y0, bz - z0, cx - x0, cy - y0, cz - z0
    rx, ry, rz = float(x[0]) - x0, float(x[1]) - y0, float(x[2]) - z0
    bcx, bcy, bcz = by * cz - bz * cy, bz * cx - bx * cz, bx * cy - by * cx  # b x c
    det = ax * bcx + ay * bcy + az * bcz
    scale = (ax * ax + ay * ay + az * az) * (bx * bx + by * by + bz * bz) * (cx * cx + cy * cy + cz * cz)
    if det * det <= tol.degenerate_tet**2 * scale:
        return None
    rcx, rcy, rcz = ry * cz - rz * cy, rz * cx - rx * cz, rx * cy - ry * cx  # r x c
    brx, bry, brz = by * rz - bz * ry, bz * rx - bx * rz, bx * ry - by * rx  # b x r
    l1 = (rx * bcx + ry * bcy + rz * bcz) / det
    l2 = (ax * rcx + ay * rcy + az * rcz) / det
    l3 = (ax * brx + ay * bry + az * brz) / det
    return np.array([1.0 - l1 - l2 - l3, l1, l2, l3])


class _ContactSet:
    """Mixin of :class:`~brachyprep.runtime.simulate.Simulator` (see the module docstring)."""

    def _rebuild(self: Simulator, frames: np.ndarray) -> None:
        fk = np.zeros(3 * len(self.contacts), bool)
        for j, c in enumerate(self.contacts):
            fk[3 * j + 1] = not c.stuck
        if self._C_w is None:
            self._C_w = self.compliance_w()
        self.ws = WorkingSystem.in_frames(self._C_w, frames, fk)
        self._frames = frames

    def _thresholds(self: Simulator) -> None:
        order = sorted(range(len(self.contacts)), key=lambda j: self.contacts[j].s)
        L = self.needle.length
        for k, j in enumerate(order):
            c = self.contacts[j]
            if c.puncture:
                c.threshold = float(self.puncture[c.region])
                continue
            nxt = self.contacts[order[k + 1]].s if k + 1 < len(order) else L
            c.threshold = float(self.friction[c.region]) * max(nxt - c.s, 0.0)

    def _maybe_add(self: Simulator, tip: np.ndarray, events: list) -> None:
        if self.contact == "footprint":
            self._maybe_add_point(tip, events)
            return
        found = self._locate_tip(tip, events)
        if found is None or found[0] == self.tip_element:
            return
        e = found[0]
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
        if self.remesh == "exact":  # the nearest corner that can move without moving a surface, if any
            d = d + np.where(self._movable[cand], 0.0, np.inf) if self._movable[cand].any() else d
        k = int(np.argmin(d))
        node = cand[k]
        # relocate: the rest position that keeps the node's current displacement (no force jump); exact:
        # the thesis's target (2.5), the tip's nominal image by the deformed element's basis functions
        rest = found[1] if self.remesh == "exact" and self.tip_location == "deformed" else tip - u_c[k]
        moved = float(np.linalg.norm(rest - base_pts[node]))
        remeshed = False
        if self.remesh == "exact":
            t0 = time.perf_counter()
            remeshed = self._move_node(node, rest)
            self.remesh_seconds.append(time.perf_counter() - t0)
            if not remeshed:
                events.append(
                    f"node {node} could not be moved (fixed, on a surface, or a tet would invert): relocated instead"
                )
        c = Contact(
            node=node,
            rest=rest,
            s=self.needle.length,
            stuck=True,
            region=reg,
            puncture=punct,
            relocation=0.0 if remeshed else moved,
            remeshed=remeshed,
        )
        self.contacts.append(c)
        self.tip_region = reg
        events.append(f"added {node} {self.region_names[reg]}" + (" (puncture)" if punct else ""))
        self.ws, self._C_w, self._Xw, self._load_map = None, None, None, None  # the contact set changed

    def _locate_tip(self: Simulator, tip: np.ndarray, events: list) -> tuple[int, np.ndarray] | None:
        """The tet holding the tip and the tip's nominal image (3,) mm; None, and the tip state reset, once
        the tip is out of the tissue.

        ``tip_location="deformed"`` (default) is the thesis's (2.5, Alg. 4.2 and 4.3): the tet whose
        *deformed* image holds the tip, and the tip mapped to the nominal mesh by that tet's basis
        functions.  Started from the last step's image moved by the tip's motion, each pass maps the tip
        through the deformed corners of the tet that holds the current estimate (the inverse of the
        piecewise-linear deformation, a Newton step) until the tet's deformed image holds it: one or two
        passes per step, four corner displacements each.  Written by hand: the tet walk of TRUS works on a
        whole deformed mesh, and the loop needs four nodes' displacements, not all of them.  With a 10-node
        bundle the corners' displacements are interpolated linearly inside the tet (the edge nodes'
        would need the global edge recovery each step).  ``"contact"``: the earlier estimate, the tip less
        the displacement of the contact nearest it (``tip_location_shift`` reports how far the two differ).
        """
        near = self._nearest_tip_contact()
        guess = tip - (np.zeros(3) if near is None else self._contact_displacement(near))
        hint = self.tip_element if self.tip_element >= 0 else self._entry_hint
        # a puncture contact not yet punctured holds the tip (2.5): the tip's image is that contact's rest
        # position, on the organ's surface, where the deformed-element test would flicker between the two
        # regions (a footprint's averaged displacement is not the field's value at its centre)
        held = any(c.puncture for c in self.contacts)
        if self.tip_location == "deformed" and self._tip_image is not None and self.contacts and not held:
            x = self._tip_image + (tip - self._tip_prev)
        else:
            x = guess
        e, _ = self.locate(x, near=hint)
        if self.tip_location == "deformed" and self.contacts and not held:
            base_pts = self.nominal if self.remesh == "exact" else self.points
            for _ in range(tol.tip_locate_passes):
                if e < 0:
                    break
                corners = self.tets[e]
                P = base_pts[corners]
                D = P + self._corner_displacements(corners)
                w = _barycentric3(D, tip)
                if w is None:  # a deformed tet with no volume: keep the estimate
                    break
                x = w @ P
                if w.min() >= -tol.sim_locate:
                    break  # Alg. 4.2: the deformed tet holds the tip
                e, _ = self.locate(x, near=e)
            self.tip_location_shift = max(self.tip_location_shift, float(np.linalg.norm(x - guess)))
        if e < 0:
            if self.tip_element >= 0:
                events.append("tip left the tissue")
            self.tip_element, self.tip_region = -1, -1
            self._tip_image = None
            return None
        self._image_motion = x - self._tip_image if self._tip_image is not None else np.zeros(3)
        self._tip_image, self._tip_prev = x, tip.copy()
        return e, x

    def _maybe_add_point(self: Simulator, tip: np.ndarray, events: list) -> None:
        """Footprint contact: a point joins where the tip is (its nominal image) when the tip has moved
        ``footprint_spacing`` from the last point added, or crossed into another region (a puncture):
        the contact set does not depend on the mesh."""
        found = self._locate_tip(tip, events)
        if found is None:
            return
        e, x = found
        self.tip_element = e
        reg = int(self.region[e])
        punct = reg != self.tip_region
        if not punct and self._last_added is not None:
            run = float(np.linalg.norm(x - self._last_added))
            if run < self.spacing:
                if run >= self.spacing - tol.footprint_lead:
                    self._ahead_due = x  # made at the end of the step, if its budget allows (_look_ahead)
                self._predict_crossing(e, x, reg)
                return
        near_enough = tol.footprint_recentre * self.sigma
        made = [a for a in (self._ahead, self._ahead_cross) if a is not None]
        ahead = next((a for a in made if float(np.linalg.norm(a.rest - x)) <= near_enough), None)
        self._ahead = self._ahead_cross = None
        if ahead is not None:
            trial, fp = ahead, ahead.footprint  # made in an earlier step (_look_ahead), centred within tolerance
            self.footprints_ahead += 1
        else:
            got = self._footprint(x)
            if got is None:
                self.tip_region = reg
                events.append(f"no stored K^-1 column around the tip in element {e}; not coupled")
                return
            fp = got
            trial = Contact(node=-1, rest=x, s=0.0, footprint=fp)
        assert fp is not None
        # no force jump: the point's rest is where the current field has carried its footprint from
        u_now = self._point_displacement(trial)
        rest, centre = tip - u_now, trial.rest  # the footprint's centre: x, or where it was made ahead
        if np.linalg.norm(rest - centre) > tol.footprint_recentre * self.sigma:
            again = self._footprint(rest)
            if again is not None:
                trial = Contact(node=-1, rest=rest, s=0.0, footprint=again)
                fp, centre = again, rest
        # the approximation: the footprint's centre off its rest position, and its displacement off u_now
        mismatch = max(
            float(np.linalg.norm(rest - centre)), float(np.linalg.norm(self._point_displacement(trial) - u_now))
        )
        self.contacts.append(
            Contact(
                node=int(fp.nodes[int(np.argmax(fp.weights))]),
                rest=rest,
                s=self.needle.length,
                stuck=True,
                region=reg,
                puncture=punct,
                relocation=mismatch,
                footprint=fp,
                row=trial.row,
            )
        )
        self._last_added = x
        self.tip_region = reg
        events.append(f"added point {self.region_names[reg]}" + (" (puncture)" if punct else ""))
        self._grow_compliance()
        self.ws, self._Xw, self._load_map = None, None, None

    def _predict_crossing(self: Simulator, e: int, x: np.ndarray, reg: int) -> None:
        """Where the tip's image, moving as in the last step, crosses into another region within
        ``tol.footprint_lead`` mm: that point's footprint and K^-1 row are then made at the end of the
        step (:meth:`_look_ahead_at`), so the step of the crossing (a puncture point) does not make them.
        The image crosses the nominal interface continuously, so the crossing is found on the nominal
        mesh by bisection along the motion (``tol.crossing_bisections`` tet tests)."""
        v = self._image_motion
        step = float(np.linalg.norm(v))
        if step <= tol.sim_still or self.direction <= 0:
            return
        u = v / step
        made = self._ahead_cross
        if made is not None and float(np.linalg.norm(made.rest - x)) <= tol.footprint_lead + step:
            return  # predicted already
        e2, _ = self.locate(x + tol.footprint_lead * u, near=e)
        if e2 < 0 or int(self.region[e2]) == reg:
            return  # no crossing within the lead (or the tissue ends: no point to make)
        lo, hi = 0.0, tol.footprint_lead
        for _ in range(tol.crossing_bisections):
            mid = 0.5 * (lo + hi)
            em, _ = self.locate(x + mid * u, near=e)
            if em >= 0 and int(self.region[em]) == reg:
                lo = mid
            else:
                hi = mid
        # the first image past the interface falls within one step of it: aim at half a step past
        self._cross_due = x + (hi + 0.5 * step) * u

    def _ahead_fits(self: Simulator) -> bool:
        """Whether making a point ahead (as long as the last one took) fits in this step's budget."""
        return self._deadline is None or time.perf_counter() + self._ahead_seconds <= self._deadline

    def _ahead_point(self: Simulator, at: np.ndarray) -> Contact | None:
        """A contact point at ``at`` (3,) mm with its footprint and K^-1 row made now, timed for
        :meth:`_ahead_fits`; None if no footprint load falls on a stored node there."""
        t0 = time.perf_counter()
        fp = self._footprint(at)
        if fp is None:
            return None
        ahead = Contact(node=-1, rest=at, s=0.0, footprint=fp)
        self._point_row(ahead)
        self._ahead_seconds = time.perf_counter() - t0
        return ahead

    def _look_ahead_at(self: Simulator, at: np.ndarray) -> None:
        """Make the predicted crossing's point (footprint and K^-1 row) now, within the step's budget."""
        if not self._ahead_fits():
            return  # would not fit in this step's budget: a later step predicts it again
        made = self._ahead_point(at)
        if made is not None:
            self._ahead_cross = made

    def _look_ahead(self: Simulator, x: np.ndarray) -> None:
        """At the end of a step that added nothing, make the next point's footprint and K^-1 row where it will join
        (``spacing`` from the last point, in the direction the tip travels), so the step that adds it does
        not (amortising the ~0.3-0.5 ms over an earlier step; used when the tip arrives within
        ``tol.footprint_recentre`` sigma of it, as at haptic rates, else made again there)."""
        assert self._last_added is not None
        run = x - self._last_added
        at = self._last_added + self.spacing * run / float(np.linalg.norm(run))
        if (
            self._ahead is not None
            and float(np.linalg.norm(self._ahead.rest - at)) <= tol.footprint_recentre * self.sigma
        ):
            return
        if not self._ahead_fits():
            return  # would not fit in this step's budget: a later step makes it
        self._ahead = self._ahead_point(at)

    def _grow_compliance(self: Simulator) -> None:
        """The condensed compliance with the footprint point just added (the last contact): its row and
        column blocks only, O(w), instead of all w^2 blocks again; the same sums as ``compliance_w``."""
        if self._C_w is None and len(self.contacts) == 1:
            self._C_w = np.zeros((0, 0))  # the first point: its own block only
        if self._C_w is None or len(self._C_w) != 3 * (len(self.contacts) - 1):
            self._C_w = None  # rebuilt whole when next needed
            return
        new = self.contacts[-1]
        fn = new.footprint
        assert fn is not None and fn.cols is not None
        R_new = self._point_row(new).reshape(3, -1, 3)  # (3, c, 3): the new point's K^-1 row per stored node
        w = len(self.contacts)
        # C_new,q for every q at once: the new row at all footprints' nodes, weighted, summed per point
        fps = [q.footprint for q in self.contacts]
        cols = np.concatenate([f.cols for f in fps])
        wts = np.concatenate([f.weights for f in fps])
        starts = np.cumsum([0] + [len(f.cols) for f in fps[:-1]])
        blocks = np.add.reduceat(R_new[:, cols, :] * wts[None, :, None], starts, axis=1)  # (3, w, 3)
        C = np.zeros((3 * w, 3 * w))
        C[:-3, :-3] = self._C_w
        if w > 1:  # C_q,new from each q's own row, for the same symmetrisation as compliance_w
            rows = np.stack([self._point_row(q) for q in self.contacts[:-1]]).reshape(w - 1, 3, -1, 3)
            mirror = np.einsum("b,qibj->qij", fn.weights, rows[:, :, fn.cols, :])  # (w-1, 3, 3)
            side = 0.5 * (blocks[:, :-1, :].reshape(3, -1) + mirror.reshape(-1, 3).T)
            C[-3:, :-3] = side
            C[:-3, -3:] = side.T
        last = blocks[:, -1, :]
        C[-3:, -3:] = 0.5 * (last + last.T)
        self._C_w = C

    def _nearest_tip_contact(self: Simulator) -> int | None:
        if not self.contacts:
            return None
        return int(np.argmax([c.s for c in self.contacts]))

    def _contact_displacement(self: Simulator, j: int) -> np.ndarray:
        c = self.contacts[j]
        return self._last_pos[j] - c.rest if j < len(self._last_pos) else np.zeros(3)

    def _solve_contacts(
        self: Simulator, base: np.ndarray, R: np.ndarray, stick: bool, events: list, frozen: bool = False
    ) -> int:
        """Solve the working system for the needle at ``base``, ``R``; switch the nodes' states.

        ``stick``: the base's motion along the shaft reversed or stopped, so every slipping node sticks
        first (Alg. 5.3 line 7; thesis 2.3: "when the needle penetration/retraction stops ... all contact
        nodes switch from slip to stick").  ``frozen``: nothing moved (base and rotation as in the last
        step), so no node breaks loose either: a node that stuck at its slip force sits exactly at its
        threshold, where rounding alone would switch it back.  Returns the number of switches."""
        w = len(self.contacts)
        if w == 0:
            self._f_local = np.zeros(0)
            self._last_pos = np.zeros((0, 3))
            return 0
        s = np.array([c.s for c in self.contacts])
        P, T = self.needle.interpolate(self._knots(base, R), s)
        frames = _frames(T, R[:, 0])
        if (
            self.ws is None
            or self._frames is None
            or len(self._frames) != w
            or np.max(np.abs(frames - self._frames)) > tol.frame_update
        ):
            self._rebuild(frames)
        switches = 0
        if stick:  # Alg. 5.3 line 7, thesis 2.3: the motion reversed or stopped -> slipping nodes stick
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
                if c.stuck and not frozen and abs(x[j, 1]) > c.threshold:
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

    def _release(self: Simulator, events: list) -> None:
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
            if self._C_w is not None and self.remesh != "exact":  # the kept contacts' blocks, as they were
                d = (3 * np.asarray(keep, np.int64)[:, None] + np.arange(3)).ravel()
                self._C_w = self._C_w[np.ix_(d, d)]
            else:
                self._C_w = None
            self.ws, self._Xw, self._load_map = None, None, None
