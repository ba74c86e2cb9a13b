"""What ``brachyprep inspect`` reports: every ROI of a patient directory's RTSTRUCT.

Each ROI is extracted as its own (optional) structure with the same rules as
the ``extract`` stage, so the report shows exactly what a build would see, plus
which scene structure each ROI would become.
"""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

from brachyprep.pipeline.adapters.dicomio import PatientDir
from brachyprep.pipeline.engine.scene import Scene, normalise_name
from brachyprep.pipeline.stages.cull import node_count_table
from brachyprep.pipeline.stages.extract import StructureSpec, configure, extract

__all__ = ["inspect_patient"]


def _key(roi_name: str, number: int) -> str:
    slug = re.sub(r"[^a-z0-9]+", "_", roi_name.casefold()).strip("_") or "roi"
    return f"roi{number}_{slug}"


def inspect_patient(patient_dir: Path, scene: Scene, cull_thresholds: tuple[float, ...] = ()) -> dict:
    """Per-ROI statistics, warnings and the scene mapping (JSON-compatible dict)."""
    files = PatientDir(Path(patient_dir)).load()
    cfg = configure(scene)
    scene_of = {alias: spec.name for spec in cfg.structures for alias in spec.aliases}
    # First pass: which ROIs exist (a spec that matches nothing, so only the tables are read).
    probe = extract(files, replace(cfg, structures=(), strictness="ignore"))
    rt = next(f for f in files.files if f.relpath == probe.rtstruct)
    numbers = {}
    for item in getattr(rt.dataset, "StructureSetROISequence", []):
        if "ROINumber" in item:
            numbers[int(item.ROINumber)] = str(getattr(item, "ROIName", f"ROI {item.ROINumber}"))
    specs = []
    for num, name in sorted(numbers.items()):
        specs.append(StructureSpec(name=_key(name, num), aliases=(normalise_name(name),), required=False))
    # Duplicate ROI names map to the same alias; keep the first spec per alias.
    seen, unique = set(), []
    for s in specs:
        if s.aliases[0] not in seen:
            seen.add(s.aliases[0])
            unique.append(s)
    result = extract(files, replace(cfg, structures=tuple(unique)))
    rois = {}
    by_name = {s.roi_name: s for s in result.structures}
    counts = node_count_table(result, cull_thresholds) if cull_thresholds else {}
    for num, name in sorted(numbers.items()):
        s = by_name.get(name)
        entry = {"roi_number": num, "roi_name": name, "scene_structure": scene_of.get(normalise_name(name))}
        if s is None:
            entry["empty"] = True
        else:
            entry.update(s.stats())
            entry["empty"] = False
            dz = s.z[1:] - s.z[:-1]
            entry["uniform_spacing"] = bool(len(dz) == 0 or (dz.max() - dz.min()) <= 0.01 * max(dz.max(), 1e-9))
            entry["branching"] = entry["max_outer_loops_per_plane"] > 1
            if s.name in counts:
                entry["cull_nodes"] = counts[s.name]
        pattern = f"'{name}'"
        entry["warnings"] = [w for w in result.warnings if pattern in w]
        rois[name if name not in rois else f"{name} #{num}"] = entry
    general = [w for w in result.warnings if not any(f"'{n}'" in w for n in numbers.values())]
    g = None if result.images is None else result.images.geometry
    return {
        "patient_dir": str(patient_dir),
        "rtstruct": result.rtstruct,
        "image_series": None
        if g is None
        else {
            "modality": g.modality,
            "slices": int(len(g.slice_z)),
            "rows": g.rows,
            "columns": g.columns,
            "pixel_spacing_mm": list(g.pixel_spacing),
            "slice_z_mm": [round(float(z), 4) for z in g.slice_z],
        },
        "rois": rois,
        "warnings": general,
        "notices": list(result.notices),
        "skipped_files": [list(x) for x in files.skipped],
    }
