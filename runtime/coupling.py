"""Needle-tissue coupling of :class:`~brachyprep.runtime.simulate.Simulator` (thesis 2.7-2.9).

"implicit" (default): the needle deflection and the tissue forces solved together for the step's
stick/slip states; "damped": the thesis's scheme, this step's tissue forces deflect the needle for the
next step scaled by the gain; "quadratic" needle strain adds the Green-Lagrange correction (2.30).
A mixin: it works on the simulator's own state.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from brachyprep.runtime.errors import FemError
from brachyprep.runtime.tolerances import tol

if TYPE_CHECKING:  # the mixin works on the simulator's state
    from brachyprep.runtime.simulate import Simulator


class _NeedleCoupling:
    """Mixin of :class:`~brachyprep.runtime.simulate.Simulator` (see the module docstring)."""

    def _knots(self: Simulator, base: np.ndarray, R: np.ndarray) -> np.ndarray:
        return base + (self._knot_nominal + self.u_hat) @ R.T

    def _forces_scene(self: Simulator) -> np.ndarray:
        """(w, 3) forces the needle puts on the contact nodes (scene frame, N)."""
        if not self.contacts:
            return np.zeros((0, 3))
        fl = self._f_local.reshape(-1, 3)
        return np.einsum("wij,wj->wi", self._frames, fl)

    def _coupled_deflection(self: Simulator, base, R, s, frames, rest, slip_force) -> np.ndarray:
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
        d3 = np.arange(3)
        G[jj[:, None], d3, i[:, None], d3] = (1 - t)[:, None]  # i and i + 1 differ: no entry is written twice
        G[jj[:, None], d3, (i + 1)[:, None], d3] = t[:, None]
        G = G[:, :, 1:, :].reshape(3 * w, 3 * nd.sections)
        fk = np.zeros(3 * w, bool)
        fk[1::3] = slip_force != 0.0
        fk[1::3] |= np.array([not c.stuck for c in self.contacts])
        KW = self.ws.KW
        D = ~fk
        S_loc = KW * np.outer(D, D)  # the displacement-known block, zero elsewhere
        yF = np.zeros(3 * w)
        yF[1::3] = slip_force  # nonzero only on force-known (slipping) dofs
        f0_loc = np.where(D, KW @ yF, yF)
        BR = np.einsum("ab,wac->wbc", R, frames)  # local -> needle frame, per node (R^T B_j)
        blocks = np.zeros((w, 3, w, 3))
        blocks[jj, :, jj, :] = BR
        Bn = blocks.reshape(3 * w, 3 * w)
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
            raise FemError(
                "the coupled needle-tissue system is singular for the current contact states",
                hint="report this bundle and needle pose",
            )
        return u

    def _quadratic_correction(self: Simulator, R: np.ndarray, events: list) -> None:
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

    def _deflect(self: Simulator, R: np.ndarray) -> float:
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
            raise FemError(
                f"the damped needle-tissue coupling diverged (needle_gain {self.gain}: deflection "
                f"{np.abs(self.u_hat).max():.3g} mm on a {self.needle.length:g} mm needle)",
                hint="lower needle_gain, or use coupling='implicit' (stable for any gain)",
            )
        return float(np.abs(delta).max())
