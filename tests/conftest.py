"""Shared fixtures: the sample patient's bundle, built once per test process."""

from __future__ import annotations

import os
import tempfile

import pytest

from brachyprep.pipeline.engine.build import build
from brachyprep.runtime.bundle import BUNDLE_FILE_NAME
from brachyprep.samples.generate import sample_dir


def pytest_configure(config):
    """Cache entries are authenticated with a per-user key (pipeline/engine/cache.py); the tests use their
    own, so they never touch the user's ~/.config (CLI subprocesses inherit it)."""
    from brachyprep.pipeline.engine.cache import KEY_ENV

    os.environ.setdefault(KEY_ENV, os.path.join(tempfile.mkdtemp(prefix="brachyprep-test-key-"), "cache.key"))


@pytest.fixture(scope="session")
def sample_build(tmp_path_factory):
    """The full build of samples/trus_phantom (BuildResult)."""
    return build(sample_dir(), outdir=tmp_path_factory.mktemp("sample_build"))


@pytest.fixture(scope="session")
def sample_bundle(sample_build):
    """Path of the sample's bundle.vtkhdf (read-only: copy it before modifying)."""
    return sample_build.outdir / BUNDLE_FILE_NAME


@pytest.fixture(scope="session")
def bundle(sample_bundle):
    """The sample bundle opened for reading (runtime.bundle.Bundle), shared by the runtime tests."""
    from brachyprep.runtime.bundle import open_bundle

    with open_bundle(sample_bundle) as b:
        yield b


@pytest.fixture(scope="session")
def tet4_build(tmp_path_factory):
    """The sample built with the thesis's linear tets (kinv.element = "tet4"): what remesh='exact' needs."""
    return build(
        sample_dir(), outdir=tmp_path_factory.mktemp("tet4_build"), scene_overrides={"kinv": {"element": "tet4"}}
    )


@pytest.fixture(scope="session")
def tet4_bundle(tet4_build):
    """The tet4 sample bundle opened for reading."""
    from brachyprep.runtime.bundle import open_bundle

    with open_bundle(tet4_build.outdir / BUNDLE_FILE_NAME) as b:
        yield b
