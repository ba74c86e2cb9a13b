"""The one DICOM writer of the samples: deterministic UIDs and file datasets with their meta header
(pydicom).  :mod:`.generate` (the bundled sample) and :mod:`.synthetic` (the tests' and the bench's
hard cases) both build on it."""

from __future__ import annotations

import uuid

__all__ = ["US_IMAGE_STORAGE", "CT_IMAGE_STORAGE", "RTSTRUCT_STORAGE", "uid", "file_dataset"]

US_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.6.1"
CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
RTSTRUCT_STORAGE = "1.2.840.10008.5.1.4.1.1.481.3"


def uid(namespace: str, *parts: object) -> str:
    """A deterministic DICOM UID: ``2.25.<UUID-5 of namespace/parts as an integer>`` (PS3.5 B.2).

    (pydicom's ``generate_uid(prefix=None)`` ignores its entropy sources and is random.)
    """
    return "2.25." + str(uuid.uuid5(uuid.NAMESPACE_OID, f"{namespace}/" + "/".join(map(str, parts))).int)


def file_dataset(sop_class: str, sop_uid: str):
    """An empty ``FileDataset`` of the SOP class and instance, Explicit VR Little Endian, with preamble."""
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import PYDICOM_IMPLEMENTATION_UID, ExplicitVRLittleEndian

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    ds = FileDataset(None, {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = sop_class
    ds.SOPInstanceUID = sop_uid
    return ds
