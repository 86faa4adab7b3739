"""NIfTI-1 and NIfTI-2 volumes (``.nii``, ``.nii.gz``), through nibabel.

The file is read into memory and parsed with ``from_bytes``, so the suffix's case does not matter,
a cut gzip stream or a short data block fails here (not later, on first use of the array), and the
temporary names of atomic writes need no recognisable extension.
"""

from __future__ import annotations

import gzip
import io
import logging
import math
import os
import struct
import warnings
import zlib
from pathlib import Path

import numpy as np

from ..errors import SkelError
from ..types import Volume
from .atomic import atomic_path

#: NIfTI spatial units (xyzt_units) as the factor to mm; "unknown" is taken as mm.
_UNIT_TO_MM = {"unknown": 1.0, "mm": 1.0, "meter": 1000.0, "micron": 1e-3}


def _line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


class _Notes(logging.Handler):
    def __init__(self):
        super().__init__()
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


def _check_size(kind, raw: bytes, path: Path) -> None:
    """Refuse, before anything is allocated, a header that declares more voxels than the file
    holds (truncated) or than this machine's memory can take."""
    try:
        header = kind.header_class.from_fileobj(io.BytesIO(raw))
        shape = tuple(int(n) for n in header.get_data_shape())
        itemsize = header.get_data_dtype().itemsize
        offset = int(header.get_data_offset())
    except Exception as exc:
        raise SkelError(f"not a readable NIfTI header ({_line(exc)})", source=path) from None
    needed = math.prod(shape) * itemsize
    if len(raw) < offset + needed:
        raise SkelError(f"truncated NIfTI image: the header declares {'x'.join(map(str, shape))}"
                        f" voxels of {itemsize} bytes ({_size(needed)}), the file holds "
                        f"{_size(max(len(raw) - offset, 0))} of data", source=path)
    memory = _physical_memory()
    if memory is not None and needed > memory:
        raise SkelError(f"the image needs {_size(needed)} ({'x'.join(map(str, shape))} voxels), "
                        f"more than this machine's memory ({_size(memory)})", source=path)


def _size(n: int) -> str:
    for unit in ("bytes", "kB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.3g} {unit}"
        n /= 1000.0
    return f"{n} bytes"


def _physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def read_nifti(path: Path) -> Volume:
    """Read a 3D NIfTI image.

    Returns
    -------
    Volume
        ``data (I, J, K)``: the stored dtype when the header sets no scaling (scl_slope 0 or NaN,
        or slope 1 and intercept 0); with scaling, ``slope * stored + intercept`` as float32 for
        stored types of 16 bits or fewer, float64 otherwise. A 4D image with one volume is
        squeezed to 3D. ``affine``: nibabel's best affine (sform, else qform, else the pixel
        dimensions), voxel -> world RAS, converted to mm from metres or microns.
    """
    import nibabel as nib

    raw = path.read_bytes()
    if not raw:
        raise SkelError("empty file, expected a NIfTI image", source=path)
    try:
        if raw[:2] == b"\x1f\x8b":
            raw = gzip.decompress(raw)
    except (OSError, EOFError, zlib.error) as exc:
        raise SkelError(f"corrupt or truncated gzip stream ({_line(exc)})", source=path) from None
    # sizeof_hdr, in either byte order, tells NIfTI-1 (348) from NIfTI-2 (540).
    sizes = struct.unpack("<i", raw[:4]) + struct.unpack(">i", raw[:4]) if len(raw) >= 4 else ()
    kinds = {348: nib.Nifti1Image, 540: nib.Nifti2Image}
    kind = next((kinds[size] for size in sizes if size in kinds), None)
    if kind is None:
        raise SkelError("not a NIfTI file (header size is neither 348 nor 540)", source=path)
    _check_size(kind, raw, path)
    notes = _Notes()
    try:
        # nibabel logs the header fields it repairs; gather them into one warning instead.
        with nib.imageglobals.LoggingOutputSuppressor():
            nib.imageglobals.logger.addHandler(notes)
            try:
                image = kind.from_bytes(raw)
            finally:
                nib.imageglobals.logger.removeHandler(notes)
        header = image.header
        if header["magic"].item() not in (b"n+1", b"n+2"):
            raise SkelError(f"expected a single-file NIfTI (magic n+1 or n+2), got magic "
                            f"{header['magic'].item()!r} (a .hdr/.img pair?)", source=path)
        slope, inter = image.dataobj.slope, image.dataobj.inter
        stored = image.get_data_dtype()
        if slope == 1 and inter == 0:
            data = np.asarray(image.dataobj.get_unscaled())
        else:
            data = image.get_fdata(dtype=np.float32 if stored.itemsize <= 2 else np.float64)
        affine = np.array(image.affine, dtype=np.float64)
        space_unit = header.get_xyzt_units()[0]
    except SkelError:
        raise
    except Exception as exc:
        raise SkelError(f"not a readable NIfTI image ({_line(exc)})", source=path) from None
    if notes.messages:
        warnings.warn(f"{path}: nibabel repaired the header: {'; '.join(notes.messages)}",
                      stacklevel=4)
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise SkelError(f"expected a 3D image, got shape {data.shape}", source=path)
    scale = _UNIT_TO_MM.get(space_unit)
    if scale is None:
        raise SkelError(f"unknown spatial unit {space_unit!r}", source=path, field="xyzt_units")
    affine[:3] *= scale
    return Volume(data, affine)


def _storable(data: np.ndarray) -> np.ndarray:
    """NIfTI has no bool and nibabel refuses 64-bit integers without being told: narrow them."""
    if data.dtype == bool:
        return data.astype(np.uint8)
    if data.dtype == np.float16:
        return data.astype(np.float32)
    if data.dtype.kind in "iu" and data.dtype.itemsize == 8:
        for narrow in (np.int32, np.uint32):
            info = np.iinfo(narrow)
            if data.min() >= info.min and data.max() <= info.max:
                return data.astype(narrow)
        return data.astype(np.float64)
    return data


def write_nifti(path: Path, volume: Volume, *, overwrite: bool = False) -> None:
    """Write ``volume`` as NIfTI-1, gzipped when ``path`` ends in ``.nii.gz``.

    Units are mm and seconds; sform and qform both hold ``volume.affine`` (code 1, scanner), the
    qform being its nearest rotation-and-zoom where the affine has shear. Data are stored in
    their dtype (bool as uint8, 64-bit integers as 32-bit when they fit, else float64), unscaled.
    """
    import nibabel as nib

    if not isinstance(volume, Volume):
        raise SkelError(f"expected a Volume, got {type(volume).__name__}", source=path)
    try:
        image = nib.Nifti1Image(_storable(volume.data), volume.affine)
        image.header.set_xyzt_units("mm", "sec")
        image.set_sform(volume.affine, code=1)
        image.set_qform(volume.affine, code=1)
        blob = image.to_bytes()
    except Exception as exc:
        raise SkelError(f"could not encode the NIfTI image ({_line(exc)})", source=path) from None
    gz = Path(path).name.lower().endswith(".gz")
    with atomic_path(path, overwrite=overwrite) as tmp:
        with (gzip.open(tmp, "wb", compresslevel=6) if gz else open(tmp, "wb")) as f:
            f.write(blob)
