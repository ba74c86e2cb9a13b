"""The real vendors' files the tests read are in the repository, unchanged from their origin."""

from __future__ import annotations

import hashlib
import json

from helpers import TESTDATA


def test_every_test_file_is_in_the_repository_with_its_recorded_checksum():
    rows = [line.split(maxsplit=1) for line in (TESTDATA / "SHA256SUMS").read_text().splitlines() if line.strip()]
    assert len(rows) == 10
    for digest, rel in rows:
        path = TESTDATA / rel.strip()
        assert hashlib.sha256(path.read_bytes()).hexdigest() == digest, rel
    listed = {rel.strip().removeprefix("./") for _, rel in rows}
    on_disk = {str(p.relative_to(TESTDATA)) for p in TESTDATA.rglob("*.dcm")}
    assert on_disk == listed  # no file without a checksum
    provenance = json.loads((TESTDATA / "PROVENANCE.json").read_text())
    assert {rel.split("/")[0] for rel in listed} <= set(provenance)
