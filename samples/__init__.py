"""brachyprep.samples: synthetic sample patients and the generator that made them."""
