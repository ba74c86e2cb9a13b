"""What a build writes outside the bundle holds no patient identity: paths and UIDs are hashed.

Patient folders are often named after the patient ("DOE_JANE_19591231"), and DICOM UIDs identify a
study.  ``build.json`` therefore records the patient folder as a keyed hash (:func:`site_hmac`, the
same key as the bundle's ``study_hash``: ``BRACHYPREP_SALT``, else a built-in salt that links builds
of one folder without being secret) unless the user asks for the path (``--record-patient-dir``), and
:func:`redact` replaces the folder's path and anything shaped like a UID in the text written.
Cache artifacts hold UIDs only as :func:`~brachyprep.pipeline.geometry.contours.uid_digest`.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re

__all__ = ["SALT_ENV", "site_hmac", "redact", "PATIENT_DIR_TOKEN"]

#: the environment variable holding a site's secret salt
SALT_ENV = "BRACHYPREP_SALT"
_DEFAULT_SALT = b"brachyprep-study-hash-v1"
#: what a patient folder's path becomes in build.json
PATIENT_DIR_TOKEN = "<PATIENT_DIR>"
#: a DICOM UID: digit groups joined by dots, at least five of them ("1.2.840.10008...."); versions have fewer
_UID = re.compile(r"(?<![\w.])[0-9]+(?:\.[0-9]+){4,}(?![\w.])")


def site_hmac(data: bytes, salt: bytes | None = None) -> tuple[str, str]:
    """(hex HMAC-SHA256 of ``data``, "site" or "default"): keyed by ``salt``, else ``BRACHYPREP_SALT``,
    else the built-in salt."""
    env = os.environ.get(SALT_ENV)
    mode = "site" if (salt is not None or env) else "default"
    key = salt if salt is not None else (env.encode() if env else _DEFAULT_SALT)
    return hmac.new(key, data, hashlib.sha256).hexdigest(), mode


def redact(text: str, paths: dict[str, str]) -> str:
    """``text`` with each key of ``paths`` replaced by its value (longest first) and every UID by
    ``uid:`` and the first 12 hex digits of its SHA-256 (equal UIDs stay recognisably equal)."""
    for old in sorted(paths, key=len, reverse=True):
        if old:
            text = text.replace(old, paths[old])
    return _UID.sub(lambda m: "uid:" + hashlib.sha256(m.group(0).encode()).hexdigest()[:12], text)
