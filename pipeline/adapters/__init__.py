"""Adapters to the external libraries the stages drive: pydicom (:mod:`.dicomio`), gmsh (:mod:`.gmshio`)
and scipy's SuperLU, with the many-column substitution it lacks (:mod:`.sparsesolve`)."""
