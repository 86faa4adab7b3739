"""ITK images: MetaImage (``.mha``, ``.mhd`` + raw) and NRRD (``.nrrd``, ``.nhdr``), through
SimpleITK, and the conversion between a Skel `Volume` and a SimpleITK image.

ITK's physical space is LPS (x to the patient's left, y posterior), Skel's world is RAS: a point
is carried across by ``F = diag(-1, -1, 1)``. `to_image` and `from_image` do that, so an image
made here and written by SimpleITK opens where it should in 3D Slicer and in pyKNEEr, and a
transform estimated by ITK between two such images maps LPS points (`transform_to_ras`).
A Volume's data index ``[i, j, k]`` is ITK's index ``(i, j, k)`` (SimpleITK's arrays are in
reverse, ``[k, j, i]``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SkelError
from ..types import Volume
from .atomic import atomic_path

#: LPS <-> RAS, for points (F) and for 4 x 4 maps (F4 @ T @ F4).
F = np.diag([-1.0, -1.0, 1.0])
F4 = np.diag([-1.0, -1.0, 1.0, 1.0])
#: What SimpleITK reads and writes here, by suffix.
SUFFIXES = (".mha", ".mhd", ".nrrd", ".nhdr")
#: numpy dtypes a scan or a label map is written with (others are refused, not cast silently).
_WRITE_DTYPES = (np.uint8, np.int8, np.uint16, np.int16, np.uint32, np.int32, np.float32,
                 np.float64)


def sitk():
    """The SimpleITK module, or a clear error naming what to install."""
    try:
        import SimpleITK
    except ImportError:
        raise SkelError("needs SimpleITK (pip install SimpleITK==2.6.0; the Blender extension "
                        "bundles it)", field="SimpleITK") from None
    return SimpleITK


def to_image(volume: Volume, dtype=None):
    """A SimpleITK image of ``volume`` in ITK's LPS physical space.

    ``dtype`` casts the data (float32 for registration, uint8 for labels); by default the
    volume's own dtype (bool as uint8).
    """
    s = sitk()
    data = np.asarray(volume.data)
    if dtype is None:
        dtype = np.uint8 if data.dtype == bool else data.dtype
    image = s.GetImageFromArray(np.ascontiguousarray(data.astype(dtype, copy=False)
                                                     .transpose(2, 1, 0)))
    A = F @ np.asarray(volume.affine, float)[:3]
    spacing = np.linalg.norm(A[:, :3], axis=0)
    image.SetSpacing(spacing.tolist())
    image.SetOrigin(A[:, 3].tolist())
    image.SetDirection((A[:, :3] / spacing).ravel().tolist())
    return image


def image_affine(image) -> np.ndarray:
    """The RAS voxel -> world matrix (4, 4) of a SimpleITK image."""
    D = np.asarray(image.GetDirection(), float).reshape(3, 3)
    affine = np.eye(4)
    affine[:3, :3] = F @ D @ np.diag(image.GetSpacing())
    affine[:3, 3] = F @ np.asarray(image.GetOrigin(), float)
    return affine


def from_image(image) -> Volume:
    """The Volume of a 3D scalar SimpleITK image (RAS world, data indexed [i, j, k])."""
    s = sitk()
    if image.GetDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 1:
        raise SkelError(f"expected a 3D image of one value per voxel, got {image.GetDimension()}"
                        f"D with {image.GetNumberOfComponentsPerPixel()} components",
                        field="image")
    data = s.GetArrayFromImage(image).transpose(2, 1, 0)
    return Volume(np.ascontiguousarray(data), image_affine(image))


def transform_to_ras(matrix, translation, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """An ITK affine map of LPS points (matrix, translation, centre) as a 4 x 4 map of RAS."""
    A = np.asarray(matrix, float).reshape(3, 3)
    c = np.asarray(center, float)
    T = np.eye(4)
    T[:3, :3] = A
    T[:3, 3] = np.asarray(translation, float) + c - A @ c
    return F4 @ T @ F4


def read_itk(path) -> Volume:
    """Read a MetaImage or NRRD scan or label map (3D, one value per voxel)."""
    s = sitk()
    path = Path(path)
    try:
        image = s.ReadImage(str(path))
    except RuntimeError as exc:
        first = next((line.strip() for line in str(exc).splitlines()
                      if "Description" in line or "ERROR" in line), str(exc).strip()[:200])
        raise SkelError(f"not a readable {path.suffix} image ({first})", source=path) from None
    if image.GetDimension() == 4 and image.GetSize()[3] == 1:
        image = image[:, :, :, 0]
    if image.GetDimension() != 3:
        raise SkelError(f"expected a 3D image, got {image.GetDimension()}D of size "
                        f"{image.GetSize()}", source=path)
    if image.GetNumberOfComponentsPerPixel() != 1:
        raise SkelError(f"expected one value per voxel, got "
                        f"{image.GetNumberOfComponentsPerPixel()} (a vector image?)",
                        source=path)
    return from_image(image)


def write_itk(path, volume: Volume, *, overwrite: bool = False) -> None:
    """Write ``volume`` as MetaImage (``.mha`` one file, compressed) or NRRD (``.nrrd``)."""
    s = sitk()
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".mha", ".nrrd"):
        raise SkelError(f"expected .mha or .nrrd (one file; .mhd and .nhdr need a second), got "
                        f"{path.suffix!r}", source=path)
    data = np.asarray(volume.data)
    if data.dtype == bool:
        data = data.astype(np.uint8)
    if data.dtype.type not in _WRITE_DTYPES:
        raise SkelError(f"expected one of {[np.dtype(t).name for t in _WRITE_DTYPES]}, got "
                        f"{data.dtype}", source=path)
    image = to_image(Volume(data, volume.affine))
    with atomic_path(path, overwrite=overwrite) as tmp:   # keeps the suffix, the format
        s.WriteImage(image, str(tmp), useCompression=True)


__all__ = ["read_itk", "write_itk", "to_image", "from_image", "image_affine",
           "transform_to_ras", "SUFFIXES", "F", "F4"]
