"""Adapters to the external libraries the stages drive: pydicom (:mod:`.dicomio`) and gmsh (:mod:`.gmshio`)."""
