"""Named tolerances: the one place for numeric thresholds used by algorithms.

Lengths in mm, angles in degrees, relative quantities dimensionless.  Algorithms
import the object ``tol`` and use its attributes, never literals, so a reviewer
can see every threshold in one file and tests can reason about them.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Tolerances", "tol"]


@dataclass(frozen=True)
class Tolerances:
    #: Contour points closer than this along the plane normal share a plane (mm).
    #: Vendors round coordinates to 0.01-0.1 mm, so planes 2 mm apart never merge.
    plane_merge: float = 0.1
    #: A contour plane within this distance of an image slice lies "on" that slice (mm).
    slice_match: float = 0.2
    #: Consecutive contour points closer than this are exact duplicates (mm).
    duplicate_point: float = 1e-6
    #: Consecutive points closer than this are near-duplicates ("double clicks", mm).
    near_duplicate_point: float = 0.5
    #: Contour points more than this far outside the reference image's extent are errors (mm).
    outside_image_margin: float = 20.0
    #: Relative deviation tolerated between a contour's points and its fitted plane.
    planarity: float = 0.05
    #: A plane-spacing ratio beyond this counts as a gap (missing slice).
    gap_factor: float = 1.5
    #: Relative spread of slice spacings below which spacing counts as uniform.
    uniform_spacing: float = 0.01
    #: |signed area| below this makes a loop degenerate (mm^2).
    degenerate_area: float = 1e-6
    #: Orthonormality tolerance for ImageOrientationPatient direction cosines.
    orientation_orthonormal: float = 1e-3
    #: PixelSpacing values that differ by more than this (mm) make slices incompatible.
    pixel_spacing_match: float = 1e-3
    #: Smallest node spacing caps and saddles aim for, whatever the culling threshold (mm).
    min_cap_spacing: float = 1.0
    #: Minimum angle asked of cap triangulations (degrees; triangle's -q).
    cap_min_angle: float = 25.0
    #: Re-slicing offset from a contour plane into the structure, so the cut is not degenerate (mm).
    reslice_offset: float = 1e-4
    #: Structures closer than this are reported: meshing needs small elements there (mm).
    min_structure_gap: float = 0.5
    #: How far the gap between structures is searched (mm); a reported gap equal to it means "at least".
    gap_search: float = 20.0
    #: Overlap volume between structures below this is numerical noise (mm^3).
    overlap_volume: float = 1e-3
    #: The level-set surface is simplified within these fractions of the target edge length,
    #: largest first, taking the first that leaves no self-intersection.
    levelset_simplify: tuple = (0.1, 0.04, 0.015)
    #: The level-set grid has at most this many cells along its longest side (its spacing grows).
    levelset_max_cells: int = 200
    #: Two triangles cross only if an edge's ends lie farther than this off the other's plane (mm).
    self_intersection: float = 1e-6
    #: Nodes this close to a box face lie on it (mm).
    fixed_face: float = 1e-6
    #: Remeshing a surface may change its volume by at most this much before a warning (%).
    remesh_volume_change_pct: float = 2.0
    #: Normal-offset steps that give a remeshed surface back the volume its chords cut off.
    remesh_volume_iterations: int = 3
    #: A tet whose |volume| is below this times its mean edge length cubed is degenerate.
    #: (A regular tet has 0.118; a 2-degree sliver about 1e-3.)
    degenerate_tet: float = 1e-8
    #: The mesh-quality targets: every tet's dihedral angles within these (degrees), its aspect ratio below
    #: this (what the chain's later links are for; the reports and benches count the tets outside them).
    target_min_dihedral: float = 15.0
    target_max_dihedral: float = 150.0
    target_max_aspect: float = 10.0
    #: Mesh repair aims every tet's dihedral angles into this window (degrees); the mesh-quality
    #: targets are 15 / 150, so the aim leaves a margin.
    repair_min_dihedral: float = 16.0
    repair_max_dihedral: float = 148.0
    #: ... and every aspect ratio (longest edge / inscribed-sphere diameter) below this (target 10);
    #: one unit of aspect ratio weighs as much as repair_aspect_weight degrees of dihedral angle.
    repair_max_aspect: float = 9.5
    repair_aspect_weight: float = 2.0
    #: At most this many Steiner nodes are added by the repair (it normally needs a handful).
    repair_max_nodes: int = 200
    #: ... and at most this many node moves (free interior nodes, box-face nodes within their face).
    repair_max_moves: int = 500
    #: Nelder-Mead stops when the new node moves less than this (mm) or the score changes less
    #: than repair_angle (degrees); a split must improve the worst angle by more than repair_angle.
    repair_position: float = 2e-2
    repair_angle: float = 1e-2
    repair_iterations: int = 150
    #: Nelder-Mead's first steps, as a fraction of the shortest edge around the node.
    repair_simplex: float = 0.25
    #: A poor tet's interior edges tried for a split, longest first.
    repair_edges: int = 3
    #: At most this many node placements are optimised in all (~1 ms each on the sample's stars).
    repair_max_runs: int = 600
    #: mesh.adapt = "auto": a first mesh with more tets outside the repair window than this goes to MMG
    #: at once (the repair's local moves mend a handful: the sample's 13; of the Eclipse phantom's 365 they
    #: leave 233); with fewer, MMG is tried only if the repair leaves some.
    adapt_poor_tets: int = 30
    #: MMG's Hausdorff bound on a structure's surface is at most this times its thickness, 3 V / A (a 2 mm
    #: urethra: 1.5 mm thick, 0.45 mm; its nodes go back onto the tiled surface after MMG, so the bound sets
    #: MMG's refinement more than the distance: 0.1 gave 11 % more nodes over the generated patients and one
    #: fewer meeting every target, benchmarks/results_anatomy.md); and an adapted mesh whose structure
    #: volume moved by more than adapt_volume_change_pct (%) from the first mesh's is not kept.
    adapt_hausdorff_thickness: float = 0.3
    adapt_volume_change_pct: float = 2.0
    #: MMG keeps a surface edge whose faces turn by more than its ridge angle (degrees, MMG's -ar) as a ridge:
    #: it runs at each angle in turn while poor tets are left.  Its default, 45, keeps the creases the wedge
    #: closing leaves near a contact rim, and the needle tets at them; 80 smooths those (the box's edges, 90,
    #: stay) for more nodes (benchmarks/results_mesh_cases.md).
    adapt_ridge_angles: tuple[float, ...] = (45.0, 80.0)
    #: Surface nodes on an edge whose two triangles' planes meet at more than this (degrees), or on a rim
    #: where three or more surface triangles share an edge, never slide (mesh repair with slide=True).
    repair_feature_angle: float = 30.0
    #: ... except an edge of a surface triangle with a corner below this (degrees): its normal is noise.
    repair_needle_angle: float = 10.0
    #: Structures closer than this (mm) touch: the mesher would need a shared interface.
    touch_gap: float = 1e-3
    #: Vertices of the arrangement's pieces this close are one vertex (mm): the cut curves are computed once
    #: per boolean, so a curve point found by two booleans may differ by rounding (~1e-12 mm).
    arrangement_weld: float = 1e-6
    #: Triangles of the arrangement with a corner angle below this (degrees) are mended along the cut curves;
    #: a tiled vertex moves at most arrangement_max_move (mm) onto a curve; an edge is flipped only between
    #: triangles whose normals differ by at most arrangement_flip_angle, and a collapse may turn no
    #: triangle's normal by more than arrangement_fold (degrees); at most arrangement_passes sweeps.
    arrangement_min_angle: float = 20.0
    arrangement_max_move: float = 2.0
    arrangement_flip_angle: float = 20.0
    arrangement_fold: float = 30.0
    arrangement_passes: int = 10
    #: Cut-curve edges shorter than this times the element size around them are collapsed along the curve.
    arrangement_short: float = 0.4
    #: A collapse may sweep at most this fraction of (star area x move) as volume (a flat star sweeps none).
    arrangement_swept: float = 0.1
    #: ... and the whole mending may change no region's volume by more than this (%).
    arrangement_volume_pct: float = 0.2
    #: Wedges: vertices within this fraction of the smaller element size (of the two structures) of a surface
    #: they nearly touch are moved across it, this far beyond it (mm).
    arrangement_wedge: float = 0.3
    arrangement_cross: float = 0.5
    #: Where gmsh cannot mesh the arrangement at all (a moved vertex lands on a cut curve: 0.003 mm edges no
    #: collapse may remove), it is made again with each of these crossing distances in turn (mm).
    arrangement_cross_retries: tuple[float, ...] = (1.0, 0.25)
    #: A nested structure out of its container by less than this (mm) only grazes it: it is pulled inside.
    arrangement_graze: float = 1.0
    #: Default probe axis below the image's bottom edge when nothing else places it (mm).
    probe_below_image: float = 10.0
    #: Stiffness ratios between regions above this are warned about (conditioning).
    stiffness_ratio_warn: float = 1e3
    #: Poisson's ratios at or above this are warned about (volumetric locking of TET4).
    nearly_incompressible: float = 0.49
    #: Fixed points whose second singular value is below this times the first are collinear
    #: (they leave a rotation free).
    collinear_fixed: float = 1e-6
    #: A boundary-condition switch whose pivot |KW_ii| is below this times max |diag KW| rebuilds
    #: KW from the compliance instead of a rank-one update (which would amplify rounding).
    sweep_pivot: float = 1e-8
    #: Relative residual ||K X - E|| / ||E|| above which K^-1 is reported as inaccurate (float64).
    kinv_residual: float = 1e-10
    #: K^-1's residual ||K X - E|| in full (dense) mode is measured on at most this many of its columns,
    #: evenly spread; the rest come from the same factor.
    kinv_residual_columns: int = 768
    #: K^-1's residual in needle mode is estimated from this many random combinations of all its columns
    #: (each adds a product with K; measuring 768 columns was a fifth of the sample's stage).
    kinv_residual_probes: int = 8
    #: Columns at a time of K^-1's dense inverse (full mode) and of its residual check (a memory slab).
    kinv_solve_chunk: int = 512
    #: K^-1's columns are solved this many bytes of (all dofs x columns) float64 at a time, and only their
    #: wanted rows kept (a 10-node CT patient: 256 MiB slabs of 368 columns instead of 1.7 GB at once).
    kinv_work_bytes: int = 256 * 2**20
    #: Dense factorisations above this many rows run the BLAS on one thread (2-thread OpenBLAS
    #: Cholesky has been seen to crash above ~15,800 rows on our 2-core machines).
    dense_threaded_rows: int = 15000
    #: A tagged voxel's position rebuilt from its element's nodes and weights must match within this (mm).
    tag_reconstruction: float = 1e-6
    #: Barycentric weights of tagged voxels must lie in [-this, 1 + this].
    tag_weight: float = 1e-9
    #: Candidate (tet, pixel) pairs evaluated at once by the plane rasteriser (memory ~ 200 B each).
    tag_chunk: int = 2_000_000
    #: Pixels this fraction of a pixel outside a tet's cross-section bounding box are still tested.
    tag_bbox_pad: float = 1e-6
    #: Pixels (and slices) kept beyond the mesh box on each side when the images are cropped to it
    #: (``tag.crop = "box"``): interpolation at the box's faces reads the neighbouring pixel and slice.
    crop_margin: int = 1
    #: Bundle datasets of at least this many bytes are chunked (fletcher32, optional gzip).
    bundle_chunk_min_bytes: int = 65536
    #: Target size of one bundle chunk (bytes); also h5py's default chunk cache size.
    bundle_chunk_bytes: int = 1 << 20
    #: gzip level of compressed bundle datasets (4: most of level 9's ratio at a fraction of its time).
    bundle_gzip_level: int = 4
    #: K^-1's block is chunked this many nodes' rows at a time (the simulator reads a node's 3 rows) and
    #: compressed at this gzip level with the byte shuffle: float64 compliances keep ~63 % of their size
    #: at any level (the sample: 12.2 -> 7.9 MB), and level 1 decompresses a node's rows in ~20 us and
    #: the whole block in ~40 ms (level 4: 30 us, 80 ms).
    bundle_kinv_chunk_nodes: int = 1
    bundle_kinv_gzip_level: int = 1
    #: zlib level of the stage cache's entries (0 stores them uncompressed, in a zlib stream): level 1
    #: takes the sample's cache from 36.2 to 20.4 MiB (K^-1's floats to ~60 %, the tags to ~6 %) with no
    #: measurable change in a cold build (benchmarks/results_cache.md); higher levels gain a few percent
    #: at several times the time.
    cache_zlib_level: int = 1
    #: Seconds between tries of a cache entry's lock held by another build making the same entry (a
    #: cohort's workers sharing one cache); the waiting build then reuses the entry.
    cache_lock_poll_s: float = 0.2
    #: Needle mesh layers are about this many shaft diameters long (TET4 bending accuracy vs cost).
    needle_layer_diameters: float = 1.0
    #: A contact node's local frame entry (a direction cosine) changing by more than this rebuilds KW
    #: from B^T C B (thesis 2.4); below it the old frame is kept (relative error of that order).
    frame_update: float = 1e-6
    #: A point whose smallest barycentric weight is above -this lies in the tet (tip location).
    sim_locate: float = 1e-9
    #: A needle line within this offset (mm) and turn (1 - |cos|) of one whose K^-1 rows were read
    #: (Simulator.prepare, or a first contact) is not read again: the radius read has room for it.
    #: Bisections along the tip image's motion that find a predicted region crossing (footprint_lead / 2^10:
    #: 0.5 um at the default lead).
    crossing_bisections: int = 10
    sim_prefetch_offset: float = 0.5
    #: mm past the entry face at which Simulator.prepare finds the first tet the tip enters and makes the
    #: entry point's footprint (used by a first step that ends within footprint_recentre sigma of it: at
    #: sigma 3 mm, first steps of 0-0.09 mm, haptic rates).
    sim_entry_probe: float = 0.03
    sim_prefetch_turn: float = 1e-4
    #: Tip location in the deformed mesh (Alg. 4.2): Newton passes through the deformed tets per step
    #: (one or two are used: the tip moves a fraction of a tet per step).
    tip_locate_passes: int = 8
    #: Tip motion along the shaft below this (mm per step) keeps the previous motion direction.
    sim_still: float = 1e-9
    #: Stick/slip passes per step (each pass re-solves after the nodes that broke loose switched).
    sim_state_passes: int = 16
    #: A slipping node this far (mm) past the tip has slid off the needle and is released.
    sim_release: float = 1e-6
    #: K^-1 rows of the stored nodes within this distance (mm) of the needle line are read in one go
    #: when the needle first meets the tissue (later node additions are then cache hits).
    sim_prefetch_radius: float = 10.0
    #: Contact footprint: the Gaussian is integrated over the tets that reach within this many sigma of
    #: its centre (whole tets, so ~1e-4 of it is left out), each with a conical Gauss rule of this many
    #: points per sigma of the tet's diameter per axis, within these bounds (n^3 points per tet).  On the
    #: sample: weights within 1.3e-3 (relative L2) of a 6-sigma, 3-per-sigma, order-16 integration, in
    #: 4 ms instead of 680 ms (tests/test_footprint.py checks the accuracy).
    footprint_cutoff: float = 3.0
    footprint_points_per_sigma: float = 0.75
    footprint_orders: tuple[int, int] = (3, 6)
    #: Contact footprint: a point's footprint is integrated again at its corrected rest position when that
    #: moved by more than this fraction of sigma from the first guess.
    footprint_recentre: float = 0.02
    #: Contact footprint along a prepared path (Simulator.prepare): lattice spacing and the largest offset
    #: from a lattice point served by the first-order expansion, in sigma (0.25 and 0.25: 0.75 mm at the
    #: default 3 mm; on the sample the weights are 0.46 % L1 from the integrated ones, median, 1.56 %
    #: at worst, tests/test_footprint.py).
    footprint_lattice: float = 0.25
    footprint_taylor: float = 0.25
    #: Contact footprint: the next point's footprint and K^-1 row are made in a step this close (mm of
    #: insertion) before the point joins, so the joining step does not make them (a device loop at
    #: 1 kHz and 20 mm/s covers 0.5 mm in 25 steps).
    footprint_lead: float = 0.5
    #: A K^-1 block up to this size (bytes) is read once and kept when many nodes' displacements are
    #: asked for (TRUS); a larger one (a full-mode bundle) has just the contact columns read each time.
    sim_block_cache_bytes: int = 512 << 20
    #: A tip depth this far (mm) beyond where the path leaves the mesh is still accepted (rounding).
    sim_depth_slack: float = 1e-6
    #: Displacements of more nodes than this are computed from the whole K^-1 block (read once).
    sim_row_read_nodes: int = 64
    #: From the kept block, the asked rows' displacements come from one product with the whole block (a
    #: streaming matrix-vector product) when the rows times the loaded columns exceed the block's size over
    #: this, and from a copy of just those entries otherwise (a gather costs about this many times more per
    #: entry than the product; on the sample, all nodes under a 411-column footprint load: 8 -> 1 ms).
    sim_gather_cost: float = 8.0
    #: Every node's displacement (TRUS frames) comes from each contact point's kept response field (every
    #: finite-element node's displacement per unit force of the point: its loaded columns of K^-1, with a
    #: 10-node model of K^-1's edge rows too, made by Simulator.keep_block) while the fields of the contact
    #: set, and those edge rows, each fit in this many bytes; beyond, from the block and a sparse solve.
    sim_field_bytes: int = 256 << 20
    #: The edge recovery of many displacement fields at once solves this many at a time.
    edge_recovery_slab: int = 128
    #: TRUS synthesis: a pixel whose smallest weight in a deformed tet is above -this lies in it
    #: (float32 weights; the deformed-to-nominal map is continuous, so a pixel this far outside its
    #: tet is mapped with an error of this times the element size times the map's gradient jump).
    trus_inside: float = 1e-4
    #: TRUS synthesis: a deformed tet whose |det J| is below this x (Frobenius norm of J)^3 is flat: no
    #: pixel maps through it (a regular tet's ratio is ~0.07; the mesher's worst are > 1e-3).
    trus_flat_volume: float = 1e-9
    #: TRUS synthesis: a plane this close (mm) to an acquired slice uses that slice's tag weights to skip
    #: the inside test for pixels deep inside their element.
    trus_on_slice: float = 1e-6
    #: TRUS synthesis: face-to-face steps a pixel may walk from its tagged element (then it is kept nominal).
    trus_walk_steps: int = 32
    #: Needle spot: long axis = this x shaft radius x (1 + depth / trus_spot_depth) (orbital elongation).
    trus_spot_elongation: float = 2.0
    #: Needle spot: depth from the probe (mm) at which the elongation has doubled.
    trus_spot_depth: float = 40.0
    #: Needle spot: short axis (along the beam) = this x shaft radius.
    trus_spot_thickness: float = 1.2
    #: A shaft tilted further than this cosine from the probe axis is drawn at this tilt.
    trus_min_cos: float = 0.2
    #: Comet tail: length behind the shaft (mm), width (x the spot's long axis), stripe period (x diameter),
    #: peak brightness (fraction of white).
    trus_tail_length: float = 8.0
    trus_tail_width: float = 0.5
    trus_tail_period: float = 1.4
    trus_tail_brightness: float = 0.6
    #: TRUS synthesis: at most this many image bands in parallel threads.
    trus_threads: int = 4
    #: Quadratic-strain needle (2.31): iterations allowed, convergence (max change / max linear
    #: displacement), and growth of the change over its first value that counts as diverging.
    needle_quadratic_iterations: int = 100
    needle_quadratic_tolerance: float = 1e-8
    needle_quadratic_growth: float = 1e3
    #: Newton solve of the quadratic needle: initial load increments, and the smallest increment
    #: (fraction of the load) tried before giving up.
    needle_newton_load_steps: int = 2
    needle_newton_min_step: float = 1.0 / 64
    #: Newton iterations per load increment (it converges quadratically: ~5-15 when it works).
    needle_newton_iterations: int = 30
    #: A damped needle deflection larger than this fraction of the needle's length has diverged.
    needle_diverged: float = 0.5
    #: Minimum number of nodes a culled loop keeps (a triangle).
    min_loop_nodes: int = 3
    #: Culling's edge grid: its cells are this many times the edges being culled (the median edge
    #: at the start, the popped edge later), so a cell holds a bounded number of edges.
    cull_grid_cell: float = 4.0

    # -- plausibility bounds on input geometry: values beyond them are damage, refused at
    # -- extraction before any stage can spend minutes on them (all in mm unless stated).
    #: Largest |coordinate| of a contour point or image position in the patient frame (10 m).
    max_patient_coordinate: float = 1.0e4
    #: PixelSpacing bounds: 1 um (microscopy is not our input) to 10 mm (coarser is not a TRUS/CT/MR).
    min_pixel_spacing: float = 1.0e-3
    max_pixel_spacing: float = 10.0
    #: Largest in-plane extent of an image (rows or columns x spacing) and of the slice stack:
    #: a CT field of view is <= 700 mm, a TRUS one <= 100 mm.
    max_image_extent: float = 1000.0
    #: Largest extent of one structure's contours along any axis: a pelvis is ~400 mm across.
    max_structure_extent: float = 1000.0

    # -- trust bounds on a bundle file (runtime/bundlecheck.py): a file beyond them is refused
    # -- before any value is read.
    #: A dataset may declare at most this many times the bytes it stores (deflate's ceiling is ~1032).
    bundle_max_compression: float = 1100.0
    #: Largest attribute (bytes): the bundle's largest is a ~100-byte method string.
    bundle_max_attribute_bytes: int = 65536
    #: Most objects (groups + datasets) and deepest group nesting a bundle may have (the sample: ~90, 3).
    bundle_max_objects: int = 20000
    bundle_max_depth: int = 8
    #: Datasets are hashed in row blocks of at most this many bytes (bounded memory for K^-1, tags).
    bundle_stream_bytes: int = 1 << 26


tol = Tolerances()
