"""Skel's data containers (DESIGN.md, "Data containers").

Frozen dataclasses over numpy arrays. Each one validates its fields on construction and raises
`SkelError` naming the field and the shape that was expected. Arrays are copied and made
read-only, so a container never changes under its user and never changes its input.

Units: mm and seconds. Transforms are column-vector 4x4 matrices, ``p_parent = T @ p_child``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import SkelError

# A rotation block counts as rigid when R^T R = I and det R = 1 within this tolerance. It is
# loose enough for float32 round trips (eps ~ 1e-7, times a few operations) and tight enough to
# reject any scaling or shear a user would care about.
RIGID_TOLERANCE = 1e-5


def _array(value: Any, name: str, *, dtype=np.float64) -> np.ndarray:
    try:
        arr = np.array(value, dtype=dtype, copy=True)
    except (TypeError, ValueError) as exc:
        raise SkelError(f"expected an array of {np.dtype(dtype).name}, got {type(value).__name__}"
                        f" ({exc})", field=name) from None
    arr.flags.writeable = False
    return arr


def _check_shape(arr: np.ndarray, name: str, expected: tuple) -> None:
    """`expected` holds ints (exact) or None (any size); raises naming the field."""
    shown = "(" + ", ".join("*" if n is None else str(n) for n in expected) + ")"
    if arr.ndim != len(expected) or any(
            n is not None and n != m for n, m in zip(expected, arr.shape)):
        raise SkelError(f"expected shape {shown}, got {arr.shape}", field=name)


def _check_finite(arr: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise SkelError(f"expected finite values, found {bad} NaN or infinite", field=name)


def _check_time(time: np.ndarray, name: str, n: int | None = None) -> None:
    _check_shape(time, name, (n,))
    _check_finite(time, name)
    if time.size > 1 and not np.all(np.diff(time) > 0):
        raise SkelError("expected strictly increasing times (seconds)", field=name)


@dataclass(frozen=True)
class Volume:
    """A scalar image on a voxel grid.

    Parameters
    ----------
    data : ndarray of shape (I, J, K)
        Voxel values, any real dtype (kept as given), finite.
    affine : ndarray of shape (4, 4)
        Voxel index (i, j, k, 1) -> world (x, y, z, 1) in mm, RAS+ (the NIfTI convention).
    """

    data: np.ndarray
    affine: np.ndarray

    def __post_init__(self):
        data = np.array(self.data, copy=True)
        if not (np.issubdtype(data.dtype, np.number) or data.dtype == bool) \
                or np.iscomplexobj(data):
            raise SkelError(f"expected real numbers, got dtype {data.dtype}", field="Volume.data")
        _check_shape(data, "Volume.data", (None, None, None))
        if 0 in data.shape:
            raise SkelError(f"expected a non-empty volume, got shape {data.shape}",
                            field="Volume.data")
        _check_finite(data, "Volume.data")
        data.flags.writeable = False
        affine = _array(self.affine, "Volume.affine")
        _check_shape(affine, "Volume.affine", (4, 4))
        _check_finite(affine, "Volume.affine")
        if not np.allclose(affine[3], [0, 0, 0, 1]):
            raise SkelError(f"expected last row [0, 0, 0, 1], got {affine[3].tolist()}",
                            field="Volume.affine")
        if abs(np.linalg.det(affine[:3, :3])) < 1e-12:
            raise SkelError("expected an invertible 3x3 block (voxel axes span 3D)",
                            field="Volume.affine")
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "affine", affine)

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.data.shape

    @property
    def spacing(self) -> np.ndarray:
        """Voxel size along i, j, k in mm, shape (3,)."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    def world(self, ijk) -> np.ndarray:
        """World position (mm, RAS) of voxel indices ``ijk`` of shape (..., 3)."""
        ijk = np.asarray(ijk, dtype=float)
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    def index(self, xyz_mm) -> np.ndarray:
        """Continuous voxel indices of world positions ``xyz_mm`` (..., 3): `world`'s inverse."""
        inverse = np.linalg.inv(self.affine)
        return np.asarray(xyz_mm, dtype=float) @ inverse[:3, :3].T + inverse[:3, 3]


@dataclass(frozen=True)
class Mesh:
    """A triangle surface.

    Parameters
    ----------
    vertices : ndarray of shape (V, 3)
        Vertex positions in mm, finite.
    faces : ndarray of shape (F, 3)
        Vertex indices of each triangle, counter-clockwise seen from outside.
    normals : ndarray of shape (V, 3), optional
        Outward unit vertex normals.
    name : str
        What the surface is ("femur", "tibial cartilage").
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    name: str = ""

    def __post_init__(self):
        vertices = _array(self.vertices, "Mesh.vertices")
        _check_shape(vertices, "Mesh.vertices", (None, 3))
        _check_finite(vertices, "Mesh.vertices")
        faces = np.array(self.faces, copy=True)
        if faces.size == 0:
            faces = faces.reshape(0, 3).astype(np.int64)
        if not np.issubdtype(faces.dtype, np.integer):
            raise SkelError(f"expected integer vertex indices, got dtype {faces.dtype}",
                            field="Mesh.faces")
        faces = faces.astype(np.int64)
        _check_shape(faces, "Mesh.faces", (None, 3))
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise SkelError(f"expected indices in [0, {len(vertices)}), got range "
                            f"[{faces.min()}, {faces.max()}]", field="Mesh.faces")
        faces.flags.writeable = False
        normals = self.normals
        if normals is not None:
            normals = _array(normals, "Mesh.normals")
            _check_shape(normals, "Mesh.normals", (len(vertices), 3))
            _check_finite(normals, "Mesh.normals")
        if not isinstance(self.name, str):
            raise SkelError(f"expected a string, got {type(self.name).__name__}",
                            field="Mesh.name")
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)
        object.__setattr__(self, "normals", normals)

    @property
    def bounds(self) -> np.ndarray:
        """Axis-aligned bounds in mm, shape (2, 3): minimum then maximum."""
        if len(self.vertices) == 0:
            return np.full((2, 3), np.nan)
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])


@dataclass(frozen=True)
class Markers:
    """Skin-marker trajectories.

    Parameters
    ----------
    names : sequence of str, length M
        Unique, non-empty marker labels.
    time : ndarray of shape (N,)
        Frame times in seconds, strictly increasing.
    xyz : ndarray of shape (N, M, 3)
        Positions in mm; NaN where a marker was not seen in that frame (a marker is seen or not
        as a whole: a NaN in one coordinate makes the whole point NaN).
    """

    names: tuple[str, ...]
    time: np.ndarray
    xyz: np.ndarray

    def __post_init__(self):
        names = tuple(self.names) if not isinstance(self.names, str) else (self.names,)
        for i, name in enumerate(names):
            if not isinstance(name, str) or not name.strip():
                raise SkelError(f"expected a non-empty string at index {i}, got {name!r}",
                                field="Markers.names")
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise SkelError(f"expected unique labels, found duplicates {dup}",
                            field="Markers.names")
        time = _array(self.time, "Markers.time")
        _check_time(time, "Markers.time")
        xyz = np.array(self.xyz, dtype=np.float64, copy=True)
        _check_shape(xyz, "Markers.xyz", (len(time), len(names), 3))
        if np.isinf(xyz).any():
            raise SkelError("expected finite positions or NaN (not seen), found infinity",
                            field="Markers.xyz")
        xyz[np.isnan(xyz).any(axis=-1)] = np.nan
        xyz.flags.writeable = False
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "time", time)
        object.__setattr__(self, "xyz", xyz)

    @property
    def n_frames(self) -> int:
        return len(self.time)

    @property
    def rate(self) -> float:
        """Frames per second, from the median frame interval (NaN with fewer than two frames)."""
        return float(1.0 / np.median(np.diff(self.time))) if len(self.time) > 1 else float("nan")

    @property
    def visible(self) -> np.ndarray:
        """Boolean (N, M): the marker was seen in that frame."""
        return ~np.isnan(self.xyz[..., 0])

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise SkelError(f"no marker named {name!r}; markers are {list(self.names)}",
                            field="Markers.names") from None

    def select(self, names) -> "Markers":
        """The markers ``names`` (in that order)."""
        idx = [self.index(n) for n in names]
        return Markers(tuple(names), self.time, self.xyz[:, idx])


def _check_rigid(matrix: np.ndarray, name: str) -> None:
    """Every frame that is not wholly NaN must be a proper rigid transform."""
    frame_nan = np.isnan(matrix).all(axis=(-2, -1))
    part_nan = np.isnan(matrix).any(axis=(-2, -1)) & ~frame_nan
    if part_nan.any() or np.isinf(matrix).any():
        raise SkelError("expected finite frames (a frame may be NaN as a whole: pose unknown), "
                        f"frame {int(np.argmax(part_nan))} is partly NaN or infinite", field=name)
    good = matrix[~frame_nan]
    if len(good) == 0:
        return
    bottom_ok = np.all(np.abs(good[:, 3] - [0, 0, 0, 1]) < RIGID_TOLERANCE, axis=1)
    rot = good[:, :3, :3]
    ortho_err = np.abs(np.swapaxes(rot, 1, 2) @ rot - np.eye(3)).max(axis=(1, 2))
    det_ok = np.abs(np.linalg.det(rot) - 1) < RIGID_TOLERANCE
    ok = bottom_ok & (ortho_err < RIGID_TOLERANCE) & det_ok
    if not ok.all():
        frame = int(np.flatnonzero(~frame_nan)[np.argmin(ok)])
        raise SkelError("expected rigid transforms (orthonormal rotation with det +1, last row "
                        f"[0, 0, 0, 1]), frame {frame} is not", field=name)


@dataclass(frozen=True)
class Poses:
    """A rigid transform per frame, ``T_parent_child``.

    Parameters
    ----------
    time : ndarray of shape (N,)
        Seconds, strictly increasing.
    matrix : ndarray of shape (N, 4, 4)
        ``p_parent = matrix[n] @ p_child``, translation in mm. A frame whose pose is unknown
        is NaN as a whole.
    parent, child : str
        The names of the two frames ("world", "femur").
    """

    time: np.ndarray
    matrix: np.ndarray
    parent: str = "world"
    child: str = "body"

    def __post_init__(self):
        time = _array(self.time, "Poses.time")
        _check_time(time, "Poses.time")
        matrix = _array(self.matrix, "Poses.matrix")
        _check_shape(matrix, "Poses.matrix", (len(time), 4, 4))
        _check_rigid(matrix, "Poses.matrix")
        object.__setattr__(self, "time", time)
        object.__setattr__(self, "matrix", matrix)

    @property
    def name(self) -> str:
        return f"T_{self.parent}_{self.child}"


@dataclass(frozen=True)
class Tracks:
    """Tracked image features in one or several cameras.

    Parameters
    ----------
    uv : ndarray of shape (C, F, P, 2)
        Pixel positions (x right, y down) of P features in F frames of C cameras; finite where
        visible, anything (NaN by convention) where not.
    visible : ndarray of bool, shape (C, F, P)
        The feature was tracked in that frame of that camera.
    cameras : tuple, optional
        One camera model per camera (added by the calibration issue), or None.
    time : ndarray of shape (F,), optional
        Frame times in seconds.
    """

    uv: np.ndarray
    visible: np.ndarray
    cameras: tuple | None = None
    time: np.ndarray | None = None

    def __post_init__(self):
        uv = np.array(self.uv, dtype=np.float64, copy=True)
        _check_shape(uv, "Tracks.uv", (None, None, None, 2))
        visible = np.array(self.visible, copy=True)
        if visible.dtype != bool:
            raise SkelError(f"expected a boolean array, got dtype {visible.dtype}",
                            field="Tracks.visible")
        _check_shape(visible, "Tracks.visible", uv.shape[:3])
        if not np.isfinite(uv[visible]).all():
            raise SkelError("expected finite positions wherever visible is True",
                            field="Tracks.uv")
        uv[~visible] = np.nan
        uv.flags.writeable = False
        visible.flags.writeable = False
        if self.cameras is not None and len(self.cameras) != uv.shape[0]:
            raise SkelError(f"expected {uv.shape[0]} camera models, got {len(self.cameras)}",
                            field="Tracks.cameras")
        time = self.time
        if time is not None:
            time = _array(time, "Tracks.time")
            _check_time(time, "Tracks.time", uv.shape[1])
        object.__setattr__(self, "uv", uv)
        object.__setattr__(self, "visible", visible)
        object.__setattr__(self, "time", time)

    @property
    def n_cameras(self) -> int:
        return self.uv.shape[0]

    @property
    def n_frames(self) -> int:
        return self.uv.shape[1]

    @property
    def n_points(self) -> int:
        return self.uv.shape[2]


@dataclass(frozen=True)
class Shapes:
    """A non-rigid reconstruction: the model of eq. 9-18.

    ``points[f] = sum_k coeffs[f, k] * basis[k]`` in the object frame; ``poses`` (if given) place
    each frame's shape in the world or camera frame.

    Parameters
    ----------
    points : ndarray of shape (F, P, 3)
        The shape of each frame (mm, or the units of the input for uncalibrated cameras).
    basis : ndarray of shape (K, P, 3)
        The K basis shapes.
    coeffs : ndarray of shape (F, K)
        The weight of each basis shape in each frame.
    poses : Poses, optional
        One pose per frame, ``T_world_object``.
    """

    points: np.ndarray
    basis: np.ndarray
    coeffs: np.ndarray
    poses: Poses | None = None

    def __post_init__(self):
        points = _array(self.points, "Shapes.points")
        _check_shape(points, "Shapes.points", (None, None, 3))
        basis = _array(self.basis, "Shapes.basis")
        _check_shape(basis, "Shapes.basis", (None, points.shape[1], 3))
        if len(basis) == 0:
            raise SkelError("expected at least one basis shape (K >= 1)", field="Shapes.basis")
        coeffs = _array(self.coeffs, "Shapes.coeffs")
        _check_shape(coeffs, "Shapes.coeffs", (points.shape[0], basis.shape[0]))
        for arr, name in ((points, "Shapes.points"), (basis, "Shapes.basis"),
                          (coeffs, "Shapes.coeffs")):
            _check_finite(arr, name)
        if self.poses is not None:
            if not isinstance(self.poses, Poses):
                raise SkelError(f"expected Poses, got {type(self.poses).__name__}",
                                field="Shapes.poses")
            if len(self.poses.time) != len(points):
                raise SkelError(f"expected {len(points)} frames, got {len(self.poses.time)}",
                                field="Shapes.poses")
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "basis", basis)
        object.__setattr__(self, "coeffs", coeffs)

    @property
    def k(self) -> int:
        return self.basis.shape[0]


# -- the Table 1 chain (built by skel.mocap.chain, stored in CHAINS.npz by skel.io.chains) --------

MR_GLOBAL = "mr_global"
MOCAP_GLOBAL = "mocap_global"

# (Table 1 name, kind, from-frame, to-frame, constant over time)
LINKS = (
    ("MR global -> MR anatomic", "direct", "mr_global", "mr_anatomic", True),
    ("MR anatomic -> MoCap anatomic", "optimisation", "mr_anatomic", "mocap_anatomic", True),
    ("MoCap anatomic -> MoCap deformed(t)", "direct", "mocap_anatomic", "mocap_deformed", False),
    ("MoCap deformed(t) -> MoCap bone(t)", "optimisation", "mocap_deformed", "mocap_bone", False),
    ("MoCap bone(t) -> MoCap global(t)", "direct", "mocap_bone", "mocap_global", False),
)
_LINK_FIELDS = ("T_mranat_mrglobal", "T_mocapanat_mranat", "T_deformed_mocapanat",
                "T_bone_deformed", "T_mocapglobal_bone")


def frame_name(segment: str, frame: str) -> str:
    """The name of a frame in `Poses`: segment-qualified except the two global frames."""
    return frame if frame in (MR_GLOBAL, MOCAP_GLOBAL) else f"{segment}_{frame}"


@dataclass(frozen=True)
class SegmentChain:
    """The five links of Table 1 for one segment, each a `Poses` ``T_to_from`` over N frames.

    Attributes
    ----------
    segment : str
        The segment ("femur", "thigh", ...); it qualifies the segment's frame names.
    T_mranat_mrglobal : Poses
        MR global -> MR anatomic (constant).
    T_mocapanat_mranat : Poses
        MR anatomic -> MoCap anatomic, the registration (constant).
    T_deformed_mocapanat : Poses
        MoCap anatomic -> MoCap deformed(t): the anatomical frame in the cluster frame.
    T_bone_deformed : Poses
        MoCap deformed(t) -> MoCap bone(t): ``[E_cb, C_cb]``, the skin motion correction.
    T_mocapglobal_bone : Poses
        MoCap bone(t) -> MoCap global(t): ``[O, P]``.
    markers_used : tuple of str
        The markers of the registration.
    registration_rms_mm : float
        Root mean square residual of the registration fit (mm).
    """

    segment: str
    T_mranat_mrglobal: Poses
    T_mocapanat_mranat: Poses
    T_deformed_mocapanat: Poses
    T_bone_deformed: Poses
    T_mocapglobal_bone: Poses
    markers_used: tuple[str, ...] = ()
    registration_rms_mm: float = float("nan")

    def __post_init__(self):
        time = None
        for name, (_, _, source, target, _) in zip(_LINK_FIELDS, LINKS):
            poses = getattr(self, name)
            if not isinstance(poses, Poses):
                raise SkelError(f"expected Poses, got {type(poses).__name__}",
                                field=f"SegmentChain.{name}")
            expected = (frame_name(self.segment, target), frame_name(self.segment, source))
            if (poses.parent, poses.child) != expected:
                raise SkelError(f"expected parent {expected[0]!r} and child {expected[1]!r}, got "
                                f"{poses.parent!r} and {poses.child!r}",
                                field=f"SegmentChain.{name}")
            if time is None:
                time = poses.time
            elif poses.time.shape != time.shape or not np.array_equal(poses.time, time):
                raise SkelError(f"expected the times of the other links ({len(time)} frames)",
                                field=f"SegmentChain.{name}")

    @property
    def time(self) -> np.ndarray:
        return self.T_mocapglobal_bone.time

    @property
    def links(self) -> list[tuple[str, Poses]]:
        """``[(Table 1 name, Poses), ...]`` in Table 1 order (the order applied to a point)."""
        return [(link[0], getattr(self, name)) for link, name in zip(LINKS, _LINK_FIELDS)]

    @property
    def kinds(self) -> tuple[str, ...]:
        """"direct" or "optimisation" for each link, as in Table 1."""
        return tuple(link[1] for link in LINKS)

    @property
    def constant(self) -> tuple[bool, ...]:
        """Whether each link is the same in every frame (one keyframe is enough)."""
        return tuple(link[4] for link in LINKS)

    def compose(self) -> Poses:
        """``T_mocapglobal_mrglobal(t)``: the product of the five links, frame by frame.

        Applied to a mesh in MR global coordinates it gives the mesh in the lab at each time.
        """
        T = np.broadcast_to(np.eye(4), (len(self.time), 4, 4))
        for _, poses in self.links:
            T = poses.matrix @ T
        T = np.array(T)
        T[np.isnan(T).any(axis=(1, 2))] = np.nan
        return Poses(self.time, T, parent=MOCAP_GLOBAL, child=MR_GLOBAL)


@dataclass(frozen=True)
class ChainStudy:
    """Chains of every segment for every method, the meshes they carry, and the truth if known."""

    name: str
    time: np.ndarray
    chains: dict            # method -> segment -> SegmentChain
    meshes: dict            # segment -> list of Mesh (MR global, mm)
    truth: dict = field(default_factory=dict)   # segment -> (N, 4, 4) T_mocapglobal_mrglobal
    fixed: str = ""
    # method -> Grood & Suntay knee angles (deg) and translations (mm), (N,) each, keyed like
    # `skel.mocap.kinematics.KneeAngles.as_dict`, of the MRI anatomical frames in the lab
    knee: dict = field(default_factory=dict)

    @property
    def methods(self) -> tuple[str, ...]:
        return tuple(self.chains)

    @property
    def segments(self) -> tuple[str, ...]:
        return tuple(next(iter(self.chains.values())))


@dataclass
class Correction:
    """Bone poses of each segment, ``T_world_<segment>``, in mm and seconds (POSES.npz/.csv)."""

    time: np.ndarray
    poses: dict[str, Poses]
    method: str
    knee: dict[str, np.ndarray] = field(default_factory=dict)
    # What the joint model forced (method "global"): per segment, rotation (deg) and centroid
    # displacement (mm) away from its own best fit, keyed "<segment>_deg" / "<segment>_mm".
    forced: dict[str, np.ndarray] = field(default_factory=dict)
    # How each marker's samples were obtained when gaps were filled (skel.mocap.gaps): per
    # marker name, (N,) int8 flags, 0 observed, 1 rigid-body fill, 2 spline fill, -1 missing.
    filled: dict[str, np.ndarray] = field(default_factory=dict)
    # The reference frame used, when the trial gave one ("auto" names the frame it chose).
    reference: int | None = None
    # Joint angles of segment pairs the user named (`--angles NAME=PROXIMAL,DISTAL`): per joint,
    # flexion, adduction and internal rotation (deg, Grood & Suntay's joint coordinate system).
    joints: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)


__all__ = ["Volume", "Mesh", "Markers", "Poses", "Tracks", "Shapes", "RIGID_TOLERANCE",
           "SegmentChain", "ChainStudy", "Correction", "LINKS", "frame_name", "MR_GLOBAL",
           "MOCAP_GLOBAL"]
