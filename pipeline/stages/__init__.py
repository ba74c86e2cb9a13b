"""The build stages, one module each; importing a module registers its stage.

The graph itself is declared once, by each stage's ``register_stage(inputs=...)``;
``brachyprep stages`` prints it.  :func:`brachyprep.pipeline.engine.build.load_stages`
imports every module of this package.
"""
