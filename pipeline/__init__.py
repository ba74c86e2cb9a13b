"""brachyprep.pipeline: the build stages and the DAG that runs them.

DICOM-RT extraction -> culling -> tiling -> meshing -> renumbering ->
{K^-1, voxel tagging} -> bundle.  Stages are pure functions over frozen
dataclasses; :mod:`brachyprep.pipeline.engine.runner` owns I/O, ordering, caching.
"""

from brachyprep.pipeline.engine.scene import Scene, load_scene, scene_from_mapping

__all__ = ["Scene", "load_scene", "scene_from_mapping"]
