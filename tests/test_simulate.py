"""Needle insertion into the sample bundle (thesis ch. 2, 5.5): contacts, stick/slip, puncture, coupling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from brachyprep.runtime.errors import ConfigError, FemError
from brachyprep.runtime.geometry import signed_volumes
from brachyprep.runtime.simulate import Simulator

SPEED = 0.25  # mm per step


@pytest.fixture(scope="module")
def insertion(bundle):
    """Flexible needle through D4 to 60 mm at 0.25 mm/step: (simulator, results)."""
    sim = Simulator(bundle)
    return sim, list(sim.insert("D4", 60.0, SPEED))


def _event_depth(results, prefix):
    for r in results:
        for e in r.events:
            if e.startswith(prefix):
                return r.depth, e
    raise AssertionError(f"no event {prefix!r}")


def test_outside_the_tissue_nothing_touches_and_zero_load_gives_zero(bundle):
    sim = Simulator(bundle)
    base, R = sim.pose("D4", -5.0)
    r = sim.step(base, R, nodes=[0, 10, 500])
    assert len(r.nodes) == 0 and not np.any(r.force) and not np.any(r.torque)
    assert np.array_equal(r.displacements, np.zeros((3, 3)))
    assert np.allclose(r.tip, [*sim.hole_xy("D4"), sim.box[0, 2] - 5.0])


def test_bad_hole_names_the_hole_and_the_choices(bundle):
    sim = Simulator(bundle)
    with pytest.raises(ConfigError, match=r"'Z9'.*D4"):
        sim.pose("Z9", 10.0)
    with pytest.raises(ConfigError, match="needle"):
        Simulator(bundle, needle="bent")


def test_insertion_results_are_finite_and_contacts_grow_along_the_path(insertion):
    sim, res = insertion
    for r in res:
        for a in (r.force, r.torque, r.tip, r.knots, r.positions, r.forces):
            assert np.all(np.isfinite(a))
    assert len(res) == 240 and math.isclose(res[-1].depth, 60.0)
    # footprint contact points: one per FOOTPRINT_SPACING mm of insertion and one per region crossing
    # (measured 12 along 60 mm: box entry, 5 mm steps, the capsule, the exit into the box)
    assert 10 <= len(res[-1].nodes) <= 16
    rest = np.array([c.rest for c in sim.contacts])
    stored = set(sim.bundle.kinv_nodes().tolist())
    for c in sim.contacts:
        assert set(c.footprint.nodes.tolist()) <= stored and 0 < c.footprint.weights.sum() <= 1 + 1e-12
    # the share on fixed nodes goes to the support: most of the entry point's (the perineum face is held,
    # measured 73 %), little of the others'
    shares = np.array([c.footprint.weights.sum() for c in sim.contacts])
    assert shares[0] < 0.5 and np.median(shares) > 0.9
    # no node moves: the points join at the tip's nominal image, and their rest positions keep the
    # footprint's displacement: the residual is the footprint's centre off the rest position, below
    # tol.footprint_recentre x sigma (measured 0.054 mm; node contacts relocate nodes by up to 13 mm here)
    assert max(r.relocation for r in res) < 0.1
    assert np.array_equal(sim.nominal_points(), sim.bundle.fe_points)
    assert np.linalg.norm(np.diff(rest, axis=0), axis=1).min() > 0.1
    # contact nodes lie on the needle.  The contact frames are those of the needle at the start of the
    # step, so a node slipping along the old tangent is off the new polyline by slip x turn (measured 4e-5 mm)
    P, _ = sim.needle.interpolate(res[-1].knots, np.array([c.s for c in sim.contacts]))
    assert np.abs(P - res[-1].positions).max() < 1e-4


def test_force_rises_at_the_prostate_capsule_then_drops_at_puncture(insertion, bundle):
    """Thesis Fig. 5.3: the needle pushes the capsule in until its puncture force, then friction alone remains."""
    _, res = insertion
    names = list(bundle.region_names)
    punct = float(bundle.read("/regions/puncture_force")[names.index("prostate")])
    d_in, ev = _event_depth(res, "added")
    assert "box (puncture)" in ev and d_in <= SPEED + 1e-9
    d_cap = next(r.depth for r in res if any(e.startswith("added") and "prostate (puncture)" in e for e in r.events))
    d_pun, ev = _event_depth(res, "punctured prostate")
    assert float(ev.split(" at ")[1].split()[0]) >= punct
    depth = np.array([r.depth for r in res])
    F = np.array([r.axial_force for r in res])
    before = F[depth < d_cap - 1e-9][-1]
    pushing = F[(depth >= d_cap - 1e-9) & (depth < d_pun - 1e-9)]
    assert len(pushing) >= 2 and np.all(np.diff(pushing) > 0)  # rising while the capsule holds
    assert pushing[-1] > before + 0.5  # measured: 0.14 N -> 0.95 N
    after = F[depth >= d_pun - 1e-9][0]
    assert after < pushing[-1] - 0.5  # the drop at puncture


def test_friction_inside_the_prostate_grows_with_the_inserted_length(insertion, bundle):
    """Each contact node carries friction per mm x the needle length it represents, so the axial force grows
    at about the prostate's friction per mm once the tip is past the capsule."""
    _, res = insertion
    mu = float(bundle.read("/regions/friction_per_mm")[list(bundle.region_names).index("prostate")])
    depth = np.array([r.depth for r in res])
    F = np.array([r.axial_force for r in res])
    a, b = np.searchsorted(depth, 25.0), np.searchsorted(depth, 50.0)
    slope = (F[b] - F[a]) / (depth[b] - depth[a])
    assert 0.8 * mu < slope < 1.2 * mu, (slope, mu)


def test_rank_one_switches_equal_a_fresh_solve_after_the_insertion(insertion):
    sim, res = insertion
    assert sum(r.switches for r in res) >= 5
    KW, fresh = sim.ws.KW, sim.ws.fresh()
    assert np.linalg.norm(KW - fresh) / np.linalg.norm(fresh) <= 1e-9


def test_displacements_read_only_the_rows_asked_for_and_match_the_block(insertion, bundle):
    sim, _ = insertion
    n = len(bundle.points)
    nodes = np.array([3, 77, 400, n // 2, n - 1])
    u = sim.displacements(nodes)
    loaded = np.unique(np.concatenate([c.footprint.nodes for c in sim.contacts]))
    f_nodes = np.zeros((len(loaded), 3))  # each point's force spread over its footprint
    for c, f in zip(sim.contacts, sim._forces_scene()):
        f_nodes[np.searchsorted(loaded, c.footprint.nodes)] += c.footprint.weights[:, None] * f
    ref = (bundle.compliance(nodes, loaded) @ f_nodes.ravel()).reshape(-1, 3)
    assert np.allclose(u, ref, rtol=1e-12, atol=1e-15)
    # the contact points move with the needle: the footprint-averaged displacement is each one's position
    # minus its rest position
    up = np.array([c.footprint.displacement(sim.displacements(c.footprint.nodes)) for c in sim.contacts])
    rest = np.array([c.rest for c in sim.contacts])
    assert np.abs(rest + up - sim._last_pos).max() < 1e-9


@pytest.mark.parametrize("needle", ["rigid", "flexible"])
def test_rolling_the_needle_about_its_axis_changes_nothing(bundle, needle):
    """The contact frames' lateral axes follow the needle's roll; the physics must not."""
    out = []
    for roll in (0.0, math.radians(37.0)):
        c, s = math.cos(roll), math.sin(roll)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        sim = Simulator(bundle, needle=needle)
        for d in np.arange(1, 41) * 0.5:
            base, R = sim.pose("c3.5", float(d))
            r = sim.step(base, R @ Rz)
        out.append(r)
    a, b = out
    assert np.array_equal(a.nodes, b.nodes)
    # the rigid needle exactly; the flexible one to the frame-update tolerance (frames turning by less
    # than tol.frame_update keep KW, so the two rolls rebuild KW at different steps)
    rtol = 1e-9 if needle == "rigid" else 1e-4
    assert np.allclose(a.force, b.force, rtol=rtol, atol=1e-12)
    assert np.allclose(a.tip, b.tip, atol=1e-6)


def test_retraction_reverses_friction_and_releases_every_node(bundle):
    sim = Simulator(bundle, needle="rigid")
    res = list(sim.insert("D4", 30.0, 0.5))
    assert res[-1].axial_force > 0.2
    back = [sim.step(*sim.pose("D4", float(d))) for d in np.arange(29.5, -2.01, -0.5)]
    assert sum("released" in e for r in back for e in r.events) == len(res[-1].nodes)
    assert all(r.axial_force < 0 for r in back[2 : len(back) // 2])  # friction now pulls the needle in
    assert len(back[-1].nodes) == 0 and not np.any(back[-1].force)


def test_when_the_needle_stops_slipping_nodes_stick_and_slip_again_when_it_moves(bundle):
    """Thesis 2.3: when penetration stops, every slipping node switches to stick in one iteration.  The
    force does not jump (each node sticks where it is, holding its slip force), nothing switches while
    the needle is held, and on resuming the nodes break loose again, so the force follows the insertion
    that never stopped."""
    for needle in ("rigid", "flexible"):
        sim, ref = Simulator(bundle, needle=needle), Simulator(bundle, needle=needle)
        moving = [sim.step(*sim.pose("D4", float(d))) for d in np.arange(0.5, 30.01, 0.5)]
        for d in np.arange(0.5, 40.01, 0.5):
            r_ref = ref.step(*ref.pose("D4", float(d)))
        assert not moving[-1].stuck.all()  # nodes slip while it advances
        held = [sim.step(*sim.pose("D4", 30.0)) for _ in range(5)]
        assert held[0].stuck.all() and held[0].switches == int((~moving[-1].stuck).sum())
        assert all(h.switches == 0 and h.stuck.all() for h in held[1:])
        assert abs(held[0].axial_force - moving[-1].axial_force) < 1e-6 + 1e-3 * abs(moving[-1].axial_force)
        assert np.allclose(held[-1].force, held[0].force, rtol=1e-6, atol=1e-9)  # the flexible needle settles
        resumed = [sim.step(*sim.pose("D4", float(d))) for d in np.arange(30.5, 40.01, 0.5)]
        assert not resumed[-1].stuck.all()
        assert abs(resumed[-1].axial_force - r_ref.axial_force) < 0.02 * abs(r_ref.axial_force), needle


def test_damped_coupling_converges_to_the_implicit_solution(bundle):
    """The thesis's damped iteration has the implicit solve's solution as its fixed point.  With node
    contacts: the footprint's entry point, mostly on the held perineum face, is so stiff that this gain
    diverges (the damped scheme is stable only for gains below ~2 / (needle x tissue stiffness))."""
    sim = Simulator(bundle, contact="node")
    list(sim.insert("D4", 25.0, 0.5))
    base, R = sim.pose("D4", 25.0)
    for _ in range(100):  # held still: the slipping nodes stick (thesis 2.3), the needle settles
        r = sim.step(base, R)
    target_u, target_f = sim.u_hat.copy(), r.force
    sim.coupling, sim.gain = "damped", 0.004
    sim.u_hat[:] = 0.0
    for _ in range(6000):
        r = sim.step(base, R)
    assert np.abs(sim.u_hat - target_u).max() < 1e-6
    assert np.allclose(r.force, target_f, atol=1e-7)


def test_damped_coupling_with_a_high_gain_is_reported_not_nan(bundle):
    sim = Simulator(bundle, coupling="damped", needle_gain=1.0)
    with pytest.raises(FemError, match="diverged"):
        for r in sim.insert("D4", 30.0, 0.5):
            assert np.all(np.isfinite(r.force))


def test_exact_remeshing_updates_K_as_a_fresh_assembly_of_the_moved_mesh(tet4_bundle):
    """remesh='exact' (thesis 2.5-2.6): the moved node's elements are re-assembled into K, and the
    factorised K' gives the same compliance as the stored K^-1 before anything moved."""
    from brachyprep.runtime import fem

    bundle = tet4_bundle
    sim = Simulator(bundle, remesh="exact", contact="node")
    # before any move: the factorisation reproduces the bundle's K^-1 block
    from brachyprep.runtime.simulate import Contact

    nodes = [int(v) for v in bundle.kinv_nodes()[:4]]
    sim.contacts = [Contact(node=v, rest=sim.points[v].copy(), s=0.0) for v in nodes]
    C_exact = sim.compliance_w()
    C_block = bundle.compliance(nodes, nodes)
    assert np.abs(C_exact - C_block).max() <= 1e-9 * np.abs(C_block).max()
    sim.reset()
    res = list(sim.insert("C3", 40.0, 0.5))
    moved = [c for c in sim.contacts if c.remeshed]
    assert len(moved) >= 3 and all(c.relocation == 0.0 for c in moved)
    assert np.abs(sim.nominal - sim.points).max() > 1.0  # nodes really moved (mm)
    # only nodes inside one region move, within their star: every region's volume is as it was
    assert all(sim._movable[c.node] for c in moved)
    for r in np.unique(sim.region):
        vol = [signed_volumes(p, sim.tets[sim.region == r]).sum() for p in (sim.points, sim.nominal)]
        assert abs(vol[1] - vol[0]) <= 1e-9 * vol[0]
    E = bundle.read("/regions/youngs_modulus")[sim.region]
    nu = bundle.read("/regions/poissons_ratio")[sim.region]
    K_fresh = fem.apply_dirichlet(fem.assemble_stiffness(sim.nominal, sim.tets, E, nu), bundle.read("/fem/fixed_nodes"))
    diff = abs(sim._K - K_fresh).max()
    assert diff <= 1e-12 * abs(K_fresh).max()
    # the relocation approximation (K unchanged) gives nearly the same forces on this path
    rel = Simulator(bundle, contact="node")
    res_rel = list(rel.insert("C3", 40.0, 0.5))
    assert abs(res[-1].axial_force - res_rel[-1].axial_force) < 0.1 * res[-1].axial_force
    sim.reset()
    assert np.array_equal(sim.nominal, sim.points) and abs(sim._K - bundle.K()).max() == 0


def test_quadratic_needle_strain_in_the_simulation_stays_close_to_linear_for_small_deflections(bundle):
    """needle_strain='quadratic' (2.30): each step adds the needle's nonlinear correction; inside the
    tissue the needle bends by fractions of a mm, so forces match the linear needle to 1 %."""
    lin = list(Simulator(bundle).insert("D4", 15.0, 1.5))
    sim = Simulator(bundle, needle_strain="quadratic")
    quad = list(sim.insert("D4", 15.0, 1.5))
    assert not [e for r in quad for e in r.events if "quadratic" in e]  # it converged every step
    assert np.abs(sim._delta).max() > 0
    for a, b in zip(lin, quad):
        assert np.all(np.isfinite(b.force))
        assert np.abs(a.force - b.force).max() <= 0.01 * max(np.abs(a.force).max(), 0.01)
    with pytest.raises(ConfigError, match="quadratic"):
        Simulator(bundle, needle="rigid", needle_strain="quadratic")


def test_all_node_displacements_without_keeping_the_block_match_the_cached_read(bundle, monkeypatch):
    import brachyprep.runtime.simulate as S
    from brachyprep.runtime.tolerances import Tolerances, tol

    monkeypatch.setattr(S, "tol", Tolerances(**{**tol.__dict__, "sim_field_bytes": 0}))  # the block's paths
    sim = Simulator(bundle)
    list(sim.insert("D4", 30.0, 1.0))
    u_cached = sim.displacements()
    assert sim._block is not None and all(c.field is None for c in sim.contacts)
    monkeypatch.setattr(S, "tol", Tolerances(**{**S.tol.__dict__, "sim_block_cache_bytes": 0}))
    sim._block = None
    u_cols = sim.displacements()
    assert sim._block is None
    assert np.allclose(u_cols, u_cached, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("contact, edge_rows", [("footprint", True), ("node", True), ("footprint", False)])
def test_every_nodes_displacement_from_the_response_fields_equals_the_block_and_the_edge_recovery(
    bundle, contact, edge_rows, monkeypatch
):
    """A TRUS frame's displacements (every node, edge nodes included) come from each contact point's kept
    response field; they must equal the product with the block plus the edge recovery's sparse solve, as
    points join (fields made one point at a time), for a subset of nodes, and with the block not kept.
    Without K^-1's edge rows (a CT-sized bundle) a point's field is made by solves in its second frame,
    and its first frame's share comes with the other new points' from one solve."""
    import brachyprep.runtime.simulate as S
    from brachyprep.runtime.tolerances import Tolerances, tol

    assert bundle.element == "tet10"
    n = len(bundle.points)
    sim = Simulator(bundle, contact=contact)
    if edge_rows:
        sim.keep_block()
        assert sim._edge_block is not None
        assert sim._edge_block.shape == (3 * (sim.n_fe - n), sim._block.shape[1])
    sub = np.array([5, 300, n - 1, n, n + 17, sim.n_fe - 1])
    plain = Tolerances(**{**tol.__dict__, "sim_field_bytes": 0})
    checked, seen, deferred = 0, set(), 0
    for i, _ in enumerate(sim.insert("D4", 50.0, 1.0), start=1):
        if i % 7 or not sim.contacts:
            continue
        u = sim.displacements()
        if edge_rows:
            assert all(c.field is not None for c in sim.contacts)
        else:  # a point seen in one frame only has no field yet
            assert all((c.field is not None) == (c.frames > 1) for c in sim.contacts)
            deferred += sum(c.field is None for c in sim.contacts)
        u_sub = sim.displacements(sub)
        seen.add(len(sim.contacts))
        monkeypatch.setattr(S, "tol", plain)
        ref = sim.displacements()  # the whole block's product, then the edge recovery
        monkeypatch.setattr(S, "tol", tol)
        scale = np.abs(ref).max()
        assert scale > 0
        assert np.abs(u - ref).max() <= 1e-12 * scale and np.abs(u_sub - ref[sub]).max() <= 1e-12 * scale
        checked += 1
    assert checked >= 5 and len(seen) >= 3  # the contact set grew between the checks
    if not edge_rows:
        assert deferred >= 3
        # corners only (the view's surfaces every move): no field is made for them without the edge rows
        frames = [c.frames for c in sim.contacts]
        corners = sim.displacements(np.arange(n))
        assert [c.frames for c in sim.contacts] == frames
        assert np.abs(corners - sim.displacements()[:n]).max() <= 1e-12 * np.abs(corners).max()
        return
    # fields made from the bundle's columns (the block not kept) are the same
    kept = [c.field for c in sim.contacts]
    for c in sim.contacts:
        c.field = None
    sim._block = None
    monkeypatch.setattr(S, "tol", Tolerances(**{**tol.__dict__, "sim_block_cache_bytes": 0}))
    sim.displacements()
    assert sim._block is None
    for c, f in zip(sim.contacts, kept):
        assert np.abs(c.field - f).max() <= 1e-12 * np.abs(f).max()


def test_every_hole_over_the_target_inserts_cleanly(bundle):
    """All 33 template holes over the prostate, flexible needle, 1 mm steps to 70 mm (past the base)."""
    holes = [str(h) for h in bundle.read("/template/holes_over_target")]
    assert len(holes) == 33
    needle = None
    punctured = 0
    for h in holes:
        sim = Simulator(bundle, needle_model=needle)
        needle = sim.needle  # build the needle model once
        res = list(sim.insert(h, 70.0, 1.0))
        assert all(np.all(np.isfinite(r.force)) and np.all(np.isfinite(r.tip)) for r in res), h
        assert 5 <= len(sim.contacts) <= 20, h
        events = [e for r in res for e in r.events]
        assert not [e for e in events if "not coupled" in e], h
        # footprint points join where the tip is: no node relocation (node contacts: up to 13 mm here)
        assert max(r.relocation for r in res) <= 1.0, h
        punctured += any(e.startswith("punctured prostate") for e in events)
    assert punctured >= 0.8 * len(holes)  # edge holes may enter the gland through an already coupled element


def test_an_insertion_tilted_by_5_degrees_follows_its_axis(bundle):
    sim = Simulator(bundle)
    a = np.radians(5.0)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])  # shaft turned towards -y
    axis = R[:, 2]
    entry = np.array([*sim.hole_xy("D3"), sim.box[0, 2]])
    for d in np.arange(1, 51) * 1.0:
        r = sim.step(entry + (d - sim.needle.length) * axis, R, depth=d)
    assert np.all(np.isfinite(r.force)) and len(r.nodes) >= 5
    straight_tip = entry + 50.0 * axis
    assert np.linalg.norm(r.tip - straight_tip) < 1.0  # the needle bends by well under a mm in this tissue
    assert r.tip[1] < entry[1] - 50.0 * np.sin(a) + 1.0  # it went where it was pointed
    P, _ = sim.needle.interpolate(r.knots, np.array([c.s for c in sim.contacts]))
    # the contact nodes ride on the tilted needle, to slip x the frames' turn within a step (1 mm steps;
    # measured 7.6e-3 mm with the 10-node tissue, which slips more than the stiffer tet4, < 1e-3)
    assert np.abs(P - r.positions).max() < 1e-2


def test_a_prepared_insertion_adds_points_without_integrating_and_grows_the_compliance_exactly(bundle):
    """Simulator.prepare: the K^-1 rows around the path are read and its footprints precomputed, so no
    point is integrated or read in the loop; at haptic-rate steps (0.02 mm) every point is made ahead,
    the region crossings included (contact._predict_crossing); the compliance grown block by block
    equals a rebuild, and so does the one left after retraction releases points; the forces are those
    of an unprepared insertion."""
    fine = Simulator(bundle)
    assert fine.prepare("D4") > 0
    read = len(fine._rows)
    for d in np.arange(1, 1501) * 0.02:  # to 30 mm
        base, R = fine.pose("D4", float(d))
        r = fine.step(base, R)
    assert fine.footprints_integrated == 0 and len(fine._rows) == read  # nothing integrated or read
    # every point was made ahead: the entry point in prepare, each region crossing a step before the
    # tip's image crossed (contact._predict_crossing), the others a spacing ahead (contact._look_ahead)
    crossings = sum(c.region != fine.contacts[k - 1].region for k, c in enumerate(fine.contacts) if k)
    assert crossings >= 1 and fine.footprints_ahead == len(fine.contacts)
    assert np.abs(fine._C_w - fine.compliance_w()).max() <= 1e-12 * np.abs(fine._C_w).max()
    plain = Simulator(bundle)
    for d in np.arange(1, 1501) * 0.02:
        base, R = plain.pose("D4", float(d))
        p = plain.step(base, R)
    assert plain.footprints_integrated > 0
    assert len(plain.contacts) == len(fine.contacts)
    assert abs(p.axial_force - r.axial_force) <= 5e-3 * abs(p.axial_force)
    # retraction releases points; the compliance kept is the rebuilt one
    for d in np.arange(1499, 500, -1) * 0.02:
        base, R = fine.pose("D4", float(d))
        r = fine.step(base, R)
    assert len(fine.contacts) < len(plain.contacts)
    if fine._C_w is not None:
        assert np.abs(fine._C_w - fine.compliance_w()).max() <= 1e-12 * np.abs(fine._C_w).max()


def test_a_step_over_its_budget_leaves_the_look_ahead_and_says_so(bundle):
    """step(budget=...): work that can wait (the next point made ahead) is not done in a step that has no
    time left; the result reports the step's time and that it went over; the points still join."""
    sim = Simulator(bundle)
    sim.prepare("D4")
    over = 0
    for d in np.arange(1, 751) * 0.02:  # to 15 mm
        base, R = sim.pose("D4", float(d))
        r = sim.step(base, R, budget=1e-9)
        over += r.over_budget
        assert r.seconds > 0
    # only the entry point was made ahead, in prepare (outside any step); nothing in the steps
    assert over == 750 and sim.footprints_ahead == 1 and len(sim.contacts) >= 3
    base, R = sim.pose("D4", 15.02)
    r = sim.step(base, R, budget=10.0)
    assert not r.over_budget


def test_the_device_loop_runs_a_fake_insertion_and_restores_the_collector(bundle):
    """runtime.device.run_loop: a servo thread at 1 kHz with a fake device going 10 mm in and out at
    40 mm/s (0.5 s: about 500 ticks); it counts ticks and missed deadlines (their number is the bench's,
    not asserted here), makes contacts, releases them on the way out, and leaves the collector on."""
    import gc

    from brachyprep.runtime.device import FakeDevice, run_loop

    sim = Simulator(bundle)
    device = FakeDevice(sim, "D4", depth=10.0, speed=40.0)
    assert device.duration == pytest.approx(0.5)
    report = run_loop(sim, device, rate=1000.0)
    s = report.summary()
    assert 100 <= s["steps"] <= 600 and 0 <= s["missed"] <= s["steps"] and s["prepare_s"] > 0
    assert s["contacts_max"] >= 2 and s["axial_force_max_N"] > 0.05
    assert len(sim.contacts) <= 1  # out again: released (the entry point may still hold at 0 mm)
    assert gc.isenabled()
    assert s["scheduling"] == "normal" and s["tick_late_ms_max"] >= 0.0
    with pytest.raises(ValueError, match="rate"):
        run_loop(sim, device, rate=0.0)
    with pytest.raises(ValueError, match="speed"):
        FakeDevice(sim, "D4", depth=10.0, speed=0.0)


def test_the_device_loop_asks_for_sched_fifo_and_says_what_it_got(bundle):
    """realtime=True runs the servo thread under SCHED_FIFO where the process may (root, CAP_SYS_NICE or
    an RLIMIT_RTPRIO) and on the normal scheduler otherwise, saying why; the calling thread's own
    scheduling is left as it was."""
    import os

    from brachyprep.runtime.device import REALTIME_PRIORITY, FakeDevice, run_loop

    before = os.sched_getscheduler(0)
    sim = Simulator(bundle)
    report = run_loop(sim, FakeDevice(sim, "D4", depth=5.0, speed=40.0), realtime=True)
    if _probe_fifo():  # root here (CI): the thread got it
        assert report.scheduling == f"SCHED_FIFO {REALTIME_PRIORITY}"
    else:
        assert report.scheduling.startswith("normal (SCHED_FIFO refused")
    assert os.sched_getscheduler(0) == before and report.steps > 50 and report.summary()["scheduling"]


def _probe_fifo() -> bool:
    """Whether this process may put a thread under SCHED_FIFO (tried on a throwaway thread)."""
    import os
    import threading

    ok = []

    def probe():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            ok.append(True)
        except OSError:
            ok.append(False)

    th = threading.Thread(target=probe)
    th.start()
    th.join()
    return ok[0]


def test_the_device_example_refuses_bad_input_in_one_line(sample_bundle, capsys):
    """python -m brachyprep.runtime.device: a missing bundle, an unknown hole, a depth past the tissue or a
    zero speed exit 2 with one line naming it, no traceback."""
    from brachyprep.runtime.device import main

    for argv, names in (
        (["/nonexistent/bundle.vtkhdf"], "/nonexistent/bundle.vtkhdf"),
        ([str(sample_bundle), "--hole", "Z9"], "Z9"),
        ([str(sample_bundle), "--depth", "500"], "500"),
        ([str(sample_bundle), "--speed", "0"], "speed"),
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and names in err and "Traceback" not in err


def _capsule_puncture(sim, hole: str) -> tuple[float | None, np.ndarray]:
    """The depth (mm) at which an insertion through ``hole`` to 40 mm in 0.25 mm steps punctures the
    prostate, and the axial force (N) at every step."""
    depth, F = None, []
    for d in np.arange(1, 161) * 0.25:
        base, R = sim.pose(hole, float(d))
        r = sim.step(base, R, depth=float(d))
        F.append(r.axial_force)
        if depth is None and any(e.startswith("punctured prostate") for e in r.events):
            depth = float(d)
    return depth, np.array(F)


@pytest.mark.parametrize("hole", ["C3", "D4"])
def test_relocate_exact_and_footprint_agree_on_the_capsule_puncture(bundle, tet4_bundle, hole):
    """Issue 24: the node relocation (K unchanged) and the exact remeshing puncture the capsule within
    0.5 mm of each other, with the base force within 0.05 N on average, and the default footprint
    contact within 0.5 mm of both.  (Before the exact remeshing kept interface nodes in place, it
    moved the capsule's nodes onto the needle and punctured D4 at 9.75 mm against 15.25 mm.)"""
    rel_d, rel_F = _capsule_puncture(Simulator(tet4_bundle, contact="node"), hole)
    ex = Simulator(tet4_bundle, contact="node", remesh="exact")
    ex_d, ex_F = _capsule_puncture(ex, hole)
    fp_d, _ = _capsule_puncture(Simulator(bundle), hole)
    assert None not in (rel_d, ex_d, fp_d)
    assert abs(rel_d - ex_d) <= 0.5 and abs(fp_d - rel_d) <= 0.5 and abs(fp_d - ex_d) <= 0.5
    assert np.abs(rel_F - ex_F).mean() <= 0.05
    assert all(ex._movable[c.node] for c in ex.contacts if c.remeshed)


def test_the_tip_is_located_in_the_deformed_mesh(bundle):
    """Alg. 4.2-4.3: the tip's tet is the one whose deformed image holds the tip, and the tip's nominal
    image maps onto the tip through that tet's corners' displacements; it differs from the earlier
    estimate (the tip less the nearest contact's displacement) by a fraction of a mm on the sample."""
    sim = Simulator(bundle)
    checked = 0
    for d in np.arange(1, 121) * 0.25:
        base, R = sim.pose("D4", float(d))
        r = sim.step(base, R, depth=float(d))
        held = any(c.puncture for c in sim.contacts)
        if d < 2 or held or sim.tip_element < 0:
            continue
        found = sim._locate_tip(r.tip, [])
        assert found is not None
        e, x = found
        corners = sim.tets[e]
        w = np.linalg.solve(
            np.vstack([np.ones(4), (sim.points[corners] + sim._corner_displacements(corners)).T]),
            np.concatenate([[1.0], r.tip]),
        )
        assert w.min() >= -1e-6  # the deformed tet holds the tip
        assert np.linalg.norm(w @ sim.points[corners] - x) <= 1e-6  # and x is its image by the basis functions
        checked += 1
    assert checked >= 80
    assert 0.0 < sim.tip_location_shift < 0.5
    old = Simulator(bundle, tip_location="contact")
    list(old.insert("D4", 30.0, 0.25))
    assert old.tip_location_shift == 0.0
    with pytest.raises(ConfigError, match="tip_location"):
        Simulator(bundle, tip_location="walk")
