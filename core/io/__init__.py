"""Every file format Skel reads or writes, one reader and one writer each (``docs/formats.md``).

Field formats into the containers of ``skel.types``: markers (``.c3d`` ezc3d, ``.trc`` text),
volumes (``.nii``/``.nii.gz`` nibabel, a DICOM folder pydicom), meshes (``.ply``/``.stl``/``.obj``
trimesh), any container as ``.npz``. Skel's own: CHAINS.npz (`chains`), SHAPES.npz (`shapes`),
TRACKS.npz and MATCHED.npz (`tracks`), POSES.npz/.csv (`poses`), the rig TOML (`rig`), named
points, features and POINTS.npz (`points`), the thickness and registration files of `skel mri`
(`mri`).

Units are converted on reading (lengths to mm, times to seconds). Every problem with an input
raises :class:`skel.errors.SkelError` naming the file. Every writer writes a temporary file beside
the target and renames it, and replaces an existing file only with ``overwrite=True``.
The heavy libraries are imported by the functions that need them.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import SkelError
from ..types import Markers, Mesh, Volume
from .chains import read_study, write_study
from .points import read_features, read_mri_markers_csv, read_points, write_points, write_points_csv
from .shapes import read_shapes, write_shapes
from .tracks import read_tracks, write_tracks

MARKER_SUFFIXES = (".c3d", ".trc")
VOLUME_SUFFIXES = (".nii", ".nii.gz", ".dcm", ".mha", ".mhd", ".nrrd", ".nhdr")
MESH_SUFFIXES = (".ply", ".stl", ".obj")
NPZ_SUFFIXES = (".npz",)
#: Every suffix :func:`read` understands (plus a folder of DICOM files).
SUPPORTED_SUFFIXES = MARKER_SUFFIXES + VOLUME_SUFFIXES + MESH_SUFFIXES + NPZ_SUFFIXES


def suffix_of(path) -> str:
    """The lower-case format suffix of ``path`` (``.nii.gz`` counts as one)."""
    name = Path(path).name.lower()
    return ".nii.gz" if name.endswith(".nii.gz") else Path(name).suffix


def _existing(path) -> Path:
    path = Path(path)
    if not path.exists():
        raise SkelError("no such file", source=path)
    return path


def _file(path, expected: str) -> Path:
    path = _existing(path)
    if not path.is_file():
        raise SkelError(f"expected a file ({expected}), got a folder", source=path)
    return path


def _sourced(path, call, *args, **kwargs):
    """Run a reader or writer; a SkelError raised by a container's checks gets the file named."""
    try:
        return call(*args, **kwargs)
    except SkelError as exc:
        if exc.source is None:
            raise SkelError(exc.reason, source=path, field=exc.field) from None
        raise
    except OSError as exc:
        raise SkelError(f"cannot access the file ({exc.strerror or exc})", source=path) from None


def _unsupported(path, allowed) -> SkelError:
    return SkelError(f"unsupported suffix {suffix_of(path) or '(none)'!r}, expected one of "
                     f"{', '.join(allowed)}", source=path)


def read_markers(path) -> Markers:
    """Read marker trajectories from a ``.c3d`` or ``.trc`` file (mm, seconds)."""
    suffix = suffix_of(path)
    if suffix not in MARKER_SUFFIXES:
        raise _unsupported(path, MARKER_SUFFIXES)
    path = _file(path, "a marker file")
    if suffix == ".c3d":
        from .c3d import read_c3d
        return _sourced(path, read_c3d, path)
    from .trc import read_trc
    return _sourced(path, read_trc, path)


def write_markers(path, markers: Markers, *, overwrite: bool = False) -> None:
    """Write markers to ``.c3d`` (float, mm) or ``.trc`` (OpenSim, tab separated, mm)."""
    suffix = suffix_of(path)
    if suffix not in MARKER_SUFFIXES:
        raise _unsupported(path, MARKER_SUFFIXES)
    if not isinstance(markers, Markers):
        raise SkelError(f"expected Markers, got {type(markers).__name__}", source=path)
    if suffix == ".c3d":
        from .c3d import write_c3d
        return _sourced(path, write_c3d, Path(path), markers, overwrite=overwrite)
    from .trc import write_trc
    return _sourced(path, write_trc, Path(path), markers, overwrite=overwrite)


def read_volume(path, *, series_uid: str | None = None) -> Volume:
    """Read a ``.nii`` / ``.nii.gz`` image, a MetaImage (``.mha``, ``.mhd``) or NRRD (``.nrrd``,
    ``.nhdr``) image, a DICOM series (a folder, or one ``.dcm`` in it), or a Volume written by
    :func:`write_npz`.

    ``series_uid`` picks the DICOM series when the folder holds several. World coordinates are
    RAS mm; see :func:`skel.io.nifti.read_nifti` and :func:`skel.io.dicom.read_dicom`.
    """
    path = _existing(path)
    suffix = suffix_of(path)
    if path.is_dir() or suffix == ".dcm":
        from .dicom import read_dicom
        return _sourced(path, read_dicom, path, series_uid=series_uid)
    if suffix in (".nii", ".nii.gz"):
        from .nifti import read_nifti
        return _sourced(path, read_nifti, _file(path, "a NIfTI image"))
    if suffix in (".mha", ".mhd", ".nrrd", ".nhdr"):
        from .itk import read_itk
        return _sourced(path, read_itk, _file(path, "an ITK image"))
    if suffix == ".npz":
        volume = read_npz(path)
        if not isinstance(volume, Volume):
            raise SkelError(f"expected a Volume, the file holds {type(volume).__name__}",
                            source=path)
        return volume
    raise _unsupported(path, VOLUME_SUFFIXES + (".npz (a Skel Volume)", "a DICOM folder"))


def write_volume(path, volume: Volume, *, overwrite: bool = False) -> None:
    """Write a volume as NIfTI-1 (``.nii``, or gzipped ``.nii.gz``), MetaImage (``.mha``) or
    NRRD (``.nrrd``), units mm."""
    if suffix_of(path) in (".mha", ".nrrd"):
        from .itk import write_itk
        return _sourced(path, write_itk, Path(path), volume, overwrite=overwrite)
    if suffix_of(path) not in (".nii", ".nii.gz"):
        raise _unsupported(path, (".nii", ".nii.gz", ".mha", ".nrrd"))
    from .nifti import write_nifti
    return _sourced(path, write_nifti, Path(path), volume, overwrite=overwrite)


def read_mesh(path) -> Mesh:
    """Read a ``.ply``, ``.stl`` or ``.obj`` surface; ``name`` is the file stem."""
    if suffix_of(path) not in MESH_SUFFIXES:
        raise _unsupported(path, MESH_SUFFIXES)
    from .mesh import read_mesh as _read
    return _sourced(path, _read, _file(path, "a mesh"))


def write_mesh(path, mesh: Mesh, *, overwrite: bool = False) -> None:
    """Write a surface as binary ``.ply``, binary ``.stl`` or ``.obj``."""
    if suffix_of(path) not in MESH_SUFFIXES:
        raise _unsupported(path, MESH_SUFFIXES)
    from .mesh import write_mesh as _write
    return _sourced(path, _write, Path(path), mesh, overwrite=overwrite)


def read_npz(path):
    """Read any Skel container from an ``.npz`` written by :func:`write_npz`."""
    from .npz import read_npz as _read
    return _sourced(path, _read, _file(path, "an NPZ archive"))


def write_npz(path, obj, *, overwrite: bool = False) -> None:
    """Write any container of ``skel.types`` (Volume, Mesh, Markers, Poses, Tracks, Shapes)."""
    from .npz import write_npz as _write
    return _sourced(path, _write, Path(path), obj, overwrite=overwrite)


def read_poses(path):
    """Read POSES.npz or POSES.csv (`skel correct`) into a `skel.types.Correction`."""
    from .poses import read_poses as _read
    return _read(path)


def write_poses(path, result, *, overwrite: bool = False) -> None:
    """Write a `skel.types.Correction` as POSES.npz or POSES.csv (by suffix)."""
    from .poses import write_poses as _write
    return _write(path, result, overwrite=overwrite)


def read_rig(path, *, translation_unit: str | None = None):
    """The camera sections of a rig TOML, translations in mm (`skel.io.rig.read_rig`)."""
    from .rig import read_rig as _read
    return _read(path, translation_unit=translation_unit)


def write_rig(path, cameras, *, overwrite: bool = False, metadata: dict | None = None) -> None:
    """Write camera sections to a rig TOML, translations in metres (`skel.io.rig.write_rig`)."""
    from .rig import write_rig as _write
    return _write(path, cameras, overwrite=overwrite, metadata=metadata)


def read(path):
    """Read any supported file (or DICOM folder) into its container, chosen by suffix."""
    path = _existing(path)
    suffix = suffix_of(path)
    if path.is_dir() or suffix in VOLUME_SUFFIXES:
        return read_volume(path)
    if suffix in MARKER_SUFFIXES:
        return read_markers(path)
    if suffix in MESH_SUFFIXES:
        return read_mesh(path)
    if suffix in NPZ_SUFFIXES:
        return read_npz(path)
    raise _unsupported(path, SUPPORTED_SUFFIXES + ("a DICOM folder",))


def write(path, obj, *, overwrite: bool = False) -> None:
    """Write ``obj`` in the format named by the suffix (``.npz`` takes any container)."""
    suffix = suffix_of(path)
    if suffix in NPZ_SUFFIXES:
        return write_npz(path, obj, overwrite=overwrite)
    writers = {Markers: (MARKER_SUFFIXES, write_markers), Volume: ((".nii", ".nii.gz"),
               write_volume), Mesh: (MESH_SUFFIXES, write_mesh)}
    allowed, writer = writers.get(type(obj), ((), None))
    if suffix not in allowed:
        raise _unsupported(path, allowed + NPZ_SUFFIXES)
    return writer(path, obj, overwrite=overwrite)


__all__ = ["SUPPORTED_SUFFIXES", "MARKER_SUFFIXES", "VOLUME_SUFFIXES", "MESH_SUFFIXES",
           "NPZ_SUFFIXES", "suffix_of", "read", "write", "read_markers", "write_markers",
           "read_volume", "write_volume", "read_mesh", "write_mesh", "read_npz", "write_npz",
           "read_study", "write_study", "read_shapes", "write_shapes", "read_tracks",
           "write_tracks", "read_poses", "write_poses", "read_rig", "write_rig",
           "read_mri_markers_csv", "write_points_csv", "read_points", "write_points",
           "read_features"]
