"""Machine-readable schemas shipped with brachyprep (the single source of truth).

* ``scene.schema.json``  - the scene configuration (TOML) schema, with defaults.
* ``bundle.schema.json`` - the HDF5 bundle layout (added with the bundle stage).
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources

__all__ = ["load_schema", "schema_names"]


def schema_names() -> list[str]:
    """Names (without ``.schema.json``) of the schemas in this package."""
    root = resources.files(__name__)
    return sorted(p.name[: -len(".schema.json")] for p in root.iterdir() if p.name.endswith(".schema.json"))


@cache
def load_schema(name: str) -> dict:
    """Return the parsed JSON Schema ``name`` (e.g. ``"scene"``)."""
    text = resources.files(__name__).joinpath(f"{name}.schema.json").read_text(encoding="utf-8")
    return json.loads(text)
