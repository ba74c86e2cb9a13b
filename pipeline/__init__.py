"""brachyprep.pipeline: the build stages and the DAG that runs them.

DICOM-RT extraction -> culling -> tiling -> meshing -> renumbering ->
{K^-1, voxel tagging} -> bundle.  Stages are pure functions over frozen
dataclasses; :mod:`brachyprep.pipeline.runner` owns I/O, ordering, caching.
"""

from brachyprep.pipeline.scene import Scene, load_scene, scene_from_mapping

__all__ = ["Scene", "load_scene", "scene_from_mapping"]
