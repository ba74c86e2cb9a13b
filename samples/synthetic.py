"""Small synthetic patient directories written in code: an image series and an RTSTRUCT with
the contours given (DICOM via pydicom).  The tests' hard cases and ``brachyprep bench``'s
stability section both build from these.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from brachyprep.samples.dicomwriter import CT_IMAGE_STORAGE, RTSTRUCT_STORAGE, US_IMAGE_STORAGE, file_dataset, uid

__all__ = [
    "circle",
    "make_patient",
    "anatomy_patient",
    "ct_patient",
    "cohort",
    "VARIATIONS",
    "VARIATION_SCENE",
    "COHORT_VARIATIONS",
]


def circle(cx: float, cy: float, r: float, n: int = 24, phase: float = 0.0) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False) + phase
    return np.c_[cx + r * np.cos(t), cy + r * np.sin(t)]


def _uid(*parts) -> str:
    return uid("brachyprep-tests", *parts)


def make_patient(
    root: Path,
    rois: dict[str, dict[float, list[np.ndarray]]],
    *,
    slice_z: Iterable[float] | None = (0.0, 5.0, 10.0, 15.0, 20.0),
    iop=(1, 0, 0, 0, 1, 0),
    origin=(-40.0, -40.0, 0.0),
    spacing: float = 0.5,
    size: tuple[int, int] = (160, 160),
    frame_uid: str | None = None,
    roi_frame_uid: str | None = None,
    patient_name: str = "TEST^PATIENT",
    contour_type: str = "CLOSED_PLANAR",
    extra_rs=None,
    modality: str = "US",
    texture_seed: int | None = None,
    pixels=None,
) -> Path:
    """Write a small image series + RTSTRUCT.

    rois : ROI name -> {slice-plane offset along the normal (mm): [loops]}, each
        loop (m, 2) in-plane mm relative to ``origin`` along the row/column directions,
        or (m, 3) already in patient mm.
    slice_z : slice offsets along the normal (mm); None writes no image series.
    texture_seed : pixels of seeded uniform noise (every grey level, so any change in how an image is
        resampled shows), instead of a constant 100.
    pixels : a function (slice index) -> (rows, columns) int16 array: a 16-bit signed series (CT
        numbers, rescale intercept -1024 stored) instead of 8-bit.
    """
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    iop = np.asarray(iop, dtype=float)
    ex, ey = iop[:3], iop[3:]
    ez = np.cross(ex, ey)
    o = np.asarray(origin, dtype=float)
    study, series, frame = _uid("study", root), _uid("series", root), frame_uid or _uid("frame", root)

    def fds(sop_class, sop_uid):
        ds = file_dataset(sop_class, sop_uid)
        ds.PatientName, ds.PatientID, ds.StudyInstanceUID = patient_name, "ID-0001", study
        return ds

    sops = []
    if slice_z is not None:
        for k, z in enumerate(slice_z):
            sop = _uid("img", root, k)
            sops.append((z, sop))
            ds = fds(CT_IMAGE_STORAGE if modality == "CT" else US_IMAGE_STORAGE, sop)
            ds.Modality = modality
            ds.SeriesInstanceUID, ds.FrameOfReferenceUID = series, frame
            ds.ImagePositionPatient = [f"{v:.4f}" for v in o + z * ez]
            ds.ImageOrientationPatient = [f"{v:.6f}" for v in iop]
            ds.PixelSpacing = [f"{spacing}", f"{spacing}"]
            ds.Rows, ds.Columns = size
            ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
            ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 8, 8, 7, 0
            if pixels is not None:
                ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
                ds.RescaleSlope, ds.RescaleIntercept = "1", "-1024"
                ds.PixelData = np.ascontiguousarray(pixels(k), dtype="<i2").tobytes()
            elif texture_seed is None:
                ds.PixelData = np.full(size, 100, dtype=np.uint8).tobytes()
            else:
                ds.PixelData = np.random.default_rng([texture_seed, k]).integers(0, 256, size, np.uint8).tobytes()
            ds.save_as(root / f"IMG_{k:03d}.dcm", enforce_file_format=True)
    rs = fds(RTSTRUCT_STORAGE, _uid("rs", root))
    rs.Modality = "RTSTRUCT"
    rs.SeriesInstanceUID = _uid("rs-series", root)
    ref_series = Dataset()
    ref_series.SeriesInstanceUID = series
    ref_study = Dataset()
    ref_study.RTReferencedSeriesSequence = Sequence([ref_series])
    ref_frame = Dataset()
    ref_frame.FrameOfReferenceUID = frame
    ref_frame.RTReferencedStudySequence = Sequence([ref_study])
    rs.ReferencedFrameOfReferenceSequence = Sequence([ref_frame])
    ssroi, roic, observations = [], [], []
    for num, (name, planes) in enumerate(rois.items(), start=1):
        item = Dataset()
        item.ROINumber, item.ROIName = num, name
        item.ReferencedFrameOfReferenceUID = roi_frame_uid or frame
        ssroi.append(item)
        obs = Dataset()  # RT ROI Observations: Type 1, as every exporter writes it
        obs.ObservationNumber, obs.ReferencedROINumber = num, num
        obs.RTROIInterpretedType, obs.ROIInterpreter = "ORGAN", ""
        observations.append(obs)
        rc = Dataset()
        rc.ReferencedROINumber = num
        cs = []
        for z, loops in planes.items():
            for loop in loops:
                loop = np.asarray(loop, dtype=float)
                pts = loop if loop.shape[1] == 3 else o + z * ez + loop[:, :1] * ex + loop[:, 1:2] * ey
                c = Dataset()
                c.ContourGeometricType = contour_type
                c.NumberOfContourPoints = len(pts)
                c.ContourData = [f"{v:.4f}" if np.isfinite(v) else "nan" for v in pts.ravel()]
                cs.append(c)
        rc.ContourSequence = Sequence(cs)
        roic.append(rc)
    rs.StructureSetROISequence = Sequence(ssroi)
    rs.ROIContourSequence = Sequence(roic)
    rs.RTROIObservationsSequence = Sequence(observations)
    if extra_rs is not None:
        extra_rs(rs)
    rs.save_as(root / "RS.dcm", enforce_file_format=True)
    return root


# ----------------------------------------------------------------------------- anatomy variations

#: Everyday contour variations a build must take (see :func:`anatomy_patient`), plus the hard sizes and
#: image geometries.  Generated independently of the committed sample (its own shapes and parameters).
VARIATIONS = (
    "plain",
    "urethra_touching",
    "urethra_exits_apex",
    "urethra_exits_base",
    "bilobed_base",
    "missing_plane",
    "uneven_spacing",
    "tiny_apex",
    "rectum_close",
    "bladder_touching",
    "noisy",
    "oblique",
    "tiny_gland",
    "huge_gland",
    "tiny_gland_urethra_out",
)

#: The scene the variations build with: the sample's structures, plus a bladder where one is drawn.
VARIATION_SCENE = """[structures.prostate]
aliases = ["prostate"]
element_size = 7.0
[structures.urethra]
aliases = ["urethra"]
element_size = 3.5
required = false
inside = "prostate"
[structures.rectum]
aliases = ["rectum"]
element_size = 10.0
required = false
cull = { method = "bounded", threshold = 8.0, max_deviation = 1.5 }
[structures.bladder]
aliases = ["bladder"]
material = "tissue"
element_size = 10.0
required = false
"""


def _gland(z: float, z0: float, z1: float, half_w: float, half_h: float, n: int, rng, noise: float) -> np.ndarray:
    """A prostate-like loop on plane z between apex z0 and base z1: an ellipse, flattened posteriorly
    (y > 0 is posterior), smallest at the apex; (n, 2) mm about the gland's centre."""
    t = np.clip((z - z0) / max(z1 - z0, 1e-9), 0.0, 1.0)
    s = 0.4 + 0.6 * np.sin(np.pi * (0.15 + 0.8 * t)) ** 0.6
    th = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(0, 0.3)
    x = half_w * s * np.cos(th)
    y = half_h * s * np.sin(th) * np.where(np.sin(th) > 0, 0.8, 1.0)
    loop = np.c_[x, y]
    if noise > 0:
        loop += rng.normal(0.0, noise, loop.shape)
    return loop


def anatomy_patient(root: Path, variation: str = "plain", seed: int = 0) -> Path:
    """Write a TRUS-like patient (US series + RTSTRUCT + scene.toml) with one contour variation.

    Scene frame as the sample's (image x right, y down = posterior, z apex -> base).  The gland is
    centred at (60, 45) mm in a 120 x 100 mm image, 11 planes 5 mm apart unless the variation says
    otherwise; the rectum lies posterior of it and the urethra inside it.  Variations
    (:data:`VARIATIONS`): the urethra touching the capsule on three planes, or continuing 10 mm past
    the apex or the base; the two basal planes bilobed (two loops each); one mid-gland plane with no
    prostate contour; uneven plane spacing (2-7 mm); a 3-point apex contour 2 mm wide; the rectum
    1 mm behind the gland; a bladder touching the base; densely clicked contours with 0.4 mm noise;
    image planes tilted 12 degrees about x; a 16 mm gland; a 64 mm gland; a 16 mm gland whose urethra
    sits where a typical gland's would, so it runs along the capsule and out of the gland.
    """
    if variation not in VARIATIONS:
        raise ValueError(f"unknown variation {variation!r}; one of {', '.join(VARIATIONS)}")
    rng = np.random.default_rng(seed + 1000 * VARIATIONS.index(variation))
    root = Path(root)
    cx, cy = 60.0 + rng.uniform(-3, 3), 45.0 + rng.uniform(-2, 2)
    half_w, half_h = rng.uniform(18.0, 23.0), rng.uniform(13.0, 16.0)
    if variation in ("tiny_gland", "tiny_gland_urethra_out"):
        half_w, half_h = 8.0, 6.5
    elif variation == "huge_gland":
        half_w, half_h = 32.0, 24.0
    zs = list(np.arange(11) * 5.0)
    if variation == "uneven_spacing":
        zs = list(np.cumsum([0.0, 2.0, 5.0, 7.0, 3.0, 6.0, 2.5, 5.5, 4.0, 7.0, 3.0]))
    z0, z1 = zs[0], zs[-1]
    n_pts = 120 if variation == "noisy" else 32
    noise = 0.4 if variation == "noisy" else 0.0
    prostate: dict[float, list[np.ndarray]] = {}
    urethra: dict[float, list[np.ndarray]] = {}
    rectum: dict[float, list[np.ndarray]] = {}
    bladder: dict[float, list[np.ndarray]] = {}
    ur = 2.6
    for k, z in enumerate(zs):
        g = _gland(z, z0, z1, half_w, half_h, n_pts, rng, noise)
        if variation == "missing_plane" and k == 5:
            pass
        elif variation == "tiny_apex" and k == 0:
            prostate[z] = [np.array([[cx - 1.0, cy + 0.6], [cx + 1.0, cy + 0.6], [cx, cy - 1.1]])]
        elif variation == "bilobed_base" and k >= len(zs) - 2:
            lobe = _gland(z, z0, z1, 0.45 * half_w, 0.8 * half_h, n_pts // 2, rng, noise)
            off = 0.55 * half_w
            prostate[z] = [lobe + [cx - off, cy], lobe + [cx + off, cy]]
        else:
            prostate[z] = [g + [cx, cy]]
        # the urethra: 4 mm anterior of the centre (y < 0) in a gland of 13 mm half-height or more, closer in
        # proportion in a smaller one, so it runs inside the gland; tiny_gland_urethra_out keeps the 4 mm, and
        # a 16 mm gland's urethra then runs along its anterior capsule and out of it at apex and base
        u_off = 4.0 if variation == "tiny_gland_urethra_out" else 4.0 * min(1.0, half_h / 13.0)
        ux, uy = cx + 0.5, cy - u_off
        if variation == "urethra_touching" and 3 <= k <= 5:
            front = -g[:, 1].min()  # the capsule's anterior extent on this plane
            uy = cy - front + ur  # the urethra's anterior edge on the capsule
        if z in prostate and len(prostate[z]) == 1 and not (variation == "tiny_apex" and k == 0):
            urethra[z] = [circle(ux, uy, ur, n=16)]  # not on a missing, bilobed or 3-point plane
        # the rectum, posterior of the gland
        gap = 1.0 if variation == "rectum_close" else 5.0
        back = cy + np.max(g[:, 1])
        rectum[z] = [circle(cx, back + gap + 11.0, 11.0, n=28)]
    if variation in ("urethra_exits_apex", "urethra_exits_base"):
        step = zs[1] - zs[0]
        extra = [z0 - step, z0 - 2 * step] if variation == "urethra_exits_apex" else [z1 + step, z1 + 2 * step]
        for z in extra:
            urethra[z] = [circle(cx + 0.5, cy - 4.0, ur, n=16)]
            rectum[z] = [circle(cx, cy + 0.8 * half_h + 16.0, 11.0, n=28)]
        zs = sorted(zs + extra)
    if variation == "bladder_touching":
        top = prostate[z1][0]
        # on the base plane the bladder neck shares the gland's anterior boundary; above it, a growing disc
        bladder[z1] = [np.vstack([top[top[:, 1] < cy], [[cx + 6.0, cy - 22.0], [cx - 6.0, cy - 22.0]]])]
        for j, z in ((1, z1 + 5.0), (2, z1 + 10.0)):
            bladder[z] = [circle(cx, cy - 2.0, 14.0 + 4.0 * j, n=32)]
        zs = sorted(set(zs) | {z1 + 5.0, z1 + 10.0})
    rois = {"Prostate": prostate, "Urethra": urethra, "Rectum": rectum}
    if bladder:
        rois["Bladder"] = bladder
    iop = (1, 0, 0, 0, 1, 0)
    if variation == "oblique":
        a = np.radians(12.0)
        iop = (1, 0, 0, 0, float(np.cos(a)), float(np.sin(a)))
    make_patient(
        root,
        rois,
        slice_z=zs,
        iop=iop,
        origin=(-60.0, -50.0, -25.0),
        spacing=0.5,
        size=(200, 240),
        patient_name=f"SYNTHETIC^{variation.upper()}",
    )
    (root / "scene.toml").write_text(VARIATION_SCENE)
    return root


# ----------------------------------------------------------------------------- a CT-sized patient


def ct_patient(
    root: Path,
    seed: int = 0,
    *,
    slices: int = 160,
    slice_spacing: float = 1.5,
    size: int = 512,
    pixel: float = 0.9,
    gap: float = 4.0,
) -> Path:
    """Write a planning-CT-sized patient (CT series + RTSTRUCT + scene.toml): ``slices`` axial slices
    ``slice_spacing`` mm apart of ``size`` x ``size`` pixels of ``pixel`` mm (default 160 x 512 x 512 at
    1.5 mm and 0.9 mm: 240 mm of a 460 mm field of view, 84 MB of 16-bit pixels), with a prostate drawn on
    every slice it crosses (about 45 mm long), the bladder above it (``gap`` mm between them) and the
    rectum behind both, as a planning CT's structure set is; the series reaches far past them, as a CT's
    does.  Pixels: soft tissue in an elliptic body with seeded noise, air outside (CT numbers stored with
    intercept -1024).  For the scale benchmark (``benchmarks/bench_scale.py``); made independently of the
    committed sample.
    """
    rng = np.random.default_rng(seed)
    root = Path(root)
    fov = size * pixel
    cx, cy = fov / 2 + rng.uniform(-5, 5), fov / 2 + rng.uniform(10, 20)  # the gland a little posterior
    z_mid = slices * slice_spacing * rng.uniform(0.4, 0.5)
    half_len, half_w, half_h = rng.uniform(20, 25), rng.uniform(20, 24), rng.uniform(15, 18)
    zs = np.arange(slices) * slice_spacing
    prostate: dict[float, list[np.ndarray]] = {}
    bladder: dict[float, list[np.ndarray]] = {}
    rectum: dict[float, list[np.ndarray]] = {}
    apex, base = z_mid - half_len, z_mid + half_len
    for z in zs:
        if apex <= z <= base:
            prostate[float(z)] = [_gland(z, apex, base, half_w, half_h, 40, rng, 0.3) + [cx, cy]]
        tb = (z - (base + gap + 25.0)) / 25.0  # a 50 mm bladder above the base
        if abs(tb) < 0.97:
            fb = np.sqrt(1 - tb * tb)
            bladder[float(z)] = [circle(cx, cy - 10.0, 30.0 * fb + 2.0, n=40)]
        if z_mid - 2 * half_len <= z <= base + 40.0:  # the rectum behind, longer than both
            rectum[float(z)] = [circle(cx, cy + half_h + gap + 12.0, 12.0, n=32)]
    yy, xx = np.mgrid[0:size, 0:size] * pixel
    body = ((xx - fov / 2) / (0.45 * fov)) ** 2 + ((yy - fov / 2) / (0.33 * fov)) ** 2 <= 1.0

    def pixels(k: int) -> np.ndarray:
        noise = np.random.default_rng([seed, k]).normal(0.0, 12.0, (size, size))
        return np.where(body, 1024 + 40 + noise, 24).astype(np.int16)  # ~40 HU tissue, -1000 HU air

    make_patient(
        root,
        {"Prostate": prostate, "Bladder": bladder, "Rectum": rectum},
        slice_z=list(zs),
        origin=(-fov / 2, -fov / 2, -100.0),
        spacing=pixel,
        size=(size, size),
        patient_name="SYNTHETIC^CT",
        modality="CT",
        pixels=pixels,
    )
    (root / "scene.toml").write_text(VARIATION_SCENE)
    return root


#: the variations a generated cohort cycles through (each builds at the defaults)
COHORT_VARIATIONS = ("plain", "noisy", "urethra_touching", "missing_plane", "rectum_close", "bladder_touching")
#: prepended to a light cohort patient's scene: one planned hole and 4-node tets, so K^-1 takes ~1 s
LIGHT_SCENE = '[template]\nholes = ["D3"]\n[kinv]\nelement = "tet4"\n'
#: appended to the scene of the cohort patient that fails meshing on purpose: a fixed patch on the prostate
#: too small to hold one surface triangle (the mesh stage refuses it, exit 2)
MESH_FAILURE_SCENE = '[fixed]\nmethod = "prostate_patch"\npatch_radius = 0.01\n'


def cohort(
    root: Path, n: int = 4, seed: int = 0, *, light: bool = True, bad: int = 0, mesh_failures: int = 0
) -> list[Path]:
    """Write a cohort folder: ``n`` good patients (:func:`anatomy_patient`, cycling through
    :data:`COHORT_VARIATIONS`, seeds ``seed``, ``seed + 1``, ...), ``bad`` patients whose RTSTRUCT is cut
    in half (the build refuses it: exit 2) and ``mesh_failures`` whose scene asks for a fixed patch no
    surface triangle fits (the mesh stage refuses it: exit 2).  ``light``: one planned hole and 4-node
    tets (a build in ~5 s instead of ~14 s).  Folders ``NN-<variation>``, ``bad-NN``, ``meshfail-NN``;
    returns them."""
    from brachyprep.samples.damage import truncate

    root = Path(root)
    out = []
    for i in range(n + bad + mesh_failures):
        variation = COHORT_VARIATIONS[i % len(COHORT_VARIATIONS)]
        if i < n:
            name = f"{i:02d}-{variation}"
        elif i < n + bad:
            name = f"bad-{i - n:02d}"
        else:
            name = f"meshfail-{i - n - bad:02d}"
        p = anatomy_patient(root / name, variation, seed=seed + i)
        scene = p / "scene.toml"
        text = scene.read_text(encoding="utf-8")
        if light:
            text = LIGHT_SCENE + text
        if name.startswith("meshfail"):
            text = MESH_FAILURE_SCENE + text
        scene.write_text(text, encoding="utf-8")
        if name.startswith("bad"):
            truncate(p / "RS.dcm", 0.5)
        out.append(p)
    return out
