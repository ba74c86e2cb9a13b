"""The installed brachyprep version, read from the package metadata in this one place (the version
itself is written once, in ``pyproject.toml``; ``CHANGELOG.md`` says what each one changed)."""

from __future__ import annotations

from importlib import metadata

__all__ = ["__version__", "package_version"]


def package_version() -> str:
    """The installed brachyprep version ("unknown" when run from a tree that was never installed)."""
    try:
        return metadata.version("brachyprep")
    except metadata.PackageNotFoundError:  # pragma: no cover - an uninstalled tree
        return "unknown"


__version__ = package_version()
