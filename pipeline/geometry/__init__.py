"""Geometry helpers of the stages: contours and their frames, contour tiling, surface
checks, tet quality and repair, template placement.  Pure numpy/scipy/shapely/trimesh; no I/O."""
