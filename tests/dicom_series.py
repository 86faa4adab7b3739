"""A synthetic DICOM series writer for the tests (pydicom), shared by the volume and the
Blender suites: the `pythonpath` of pyproject.toml puts tests/ on the path."""

from __future__ import annotations

import numpy as np


def _ds(value: float) -> str:
    return f"{value:.6f}"   # DICOM DS strings hold at most 16 characters


def write_series(folder, pixels, row, col, spacing, positions, *, series_uid=None, slope=None,
                 intercept=None, order=None, drop=None):
    """One single-frame MR slice per file; ``pixels`` (K, rows, columns) int16; positions (K, 3).

    Files get random names and instance numbers in ``order``, so only the positions tell the
    slice order. ``drop`` = (slice, tag) leaves a tag out. Returns the series UID.
    """
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, MRImageStorage, generate_uid

    series_uid = series_uid or generate_uid()
    order = np.arange(len(pixels)) if order is None else order
    for k, image in enumerate(pixels):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = MRImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = Dataset()
        ds.file_meta = meta
        ds.SOPClassUID, ds.SOPInstanceUID = MRImageStorage, meta.MediaStorageSOPInstanceUID
        ds.Modality = "MR"
        ds.StudyInstanceUID = "1.2.3.4"
        ds.SeriesInstanceUID = series_uid
        ds.InstanceNumber = int(order[k]) + 1
        ds.ImageOrientationPatient = [_ds(v) for v in (*row, *col)]
        ds.ImagePositionPatient = [_ds(v) for v in positions[k]]
        ds.PixelSpacing = [_ds(v) for v in spacing]
        ds.SliceThickness = _ds(1.0)
        ds.Rows, ds.Columns = image.shape
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
        if slope is not None:
            ds.RescaleSlope, ds.RescaleIntercept = _ds(slope), _ds(intercept)
        ds.PixelData = image.astype("<i2").tobytes()
        if drop is not None and drop[0] == k:
            delattr(ds, drop[1])
        ds.save_as(folder / f"{generate_uid()[-12:]}_{order[k]:03d}.dcm", enforce_file_format=True)
    return series_uid


def write_volume_series(folder, volume) -> str:
    """``volume`` (a skel.types.Volume, RAS mm) as one MR slice per file (LPS), int16 with a
    rescale slope, as a scanner writes it. Returns the series UID."""
    lps = np.diag([-1.0, -1.0, 1.0, 1.0]) @ volume.affine
    di, dj = lps[:3, 0], lps[:3, 1]
    # A power of ten, so that the 6 decimals of a DICOM DS string hold it exactly.
    slope = 10.0 ** np.ceil(np.log10(float(np.abs(volume.data).max()) / 30000.0))
    pixels = np.stack([np.round(volume.data[:, :, k].T / slope)
                       for k in range(volume.data.shape[2])]).astype(np.int16)
    positions = np.array([(lps @ [0, 0, k, 1])[:3] for k in range(volume.data.shape[2])])
    return write_series(folder, pixels, di / np.linalg.norm(di), dj / np.linalg.norm(dj),
                        (np.linalg.norm(dj), np.linalg.norm(di)), positions, slope=slope,
                        intercept=0.0)
