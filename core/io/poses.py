"""POSES.npz and POSES.csv: the bone poses of `skel correct` (a `skel.types.Correction`), with
the knee angles; the layouts are in ``docs/formats.md``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SkelError
from ..geometry import make_transform, quaternion_from_rotation, rotation_from_quaternion
from ..types import Correction, Poses
from .atomic import atomic_path
from .npz import load_arrays, write_arrays

POSE_COLUMNS = ("x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz")


def _suffix(path) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in (".npz", ".csv"):
        raise SkelError(f"unsupported suffix {suffix or '(none)'!r}, expected .npz or .csv",
                        source=path)
    return suffix


def write_poses(path, result: Correction, *, overwrite: bool = False) -> None:
    """NPZ (``time``, ``T_world_<segment>`` (N, 4, 4) mm, knee angles) or CSV by suffix.

    The CSV has one row per frame: ``time_s``, then per segment its origin in mm and its
    orientation as a unit quaternion, scalar first (``qw, qx, qy, qz``), then the knee angles.
    """
    path = Path(path)
    if _suffix(path) == ".npz":
        arrays = {"time": result.time, "method": np.array(result.method)}
        arrays.update({f"T_world_{n}": p.matrix for n, p in result.poses.items()})
        arrays.update({f"knee_{k}": v for k, v in result.knee.items()})
        arrays.update({f"forced_{k}": v for k, v in result.forced.items()})
        if result.filled:
            arrays["filled_markers"] = np.array(list(result.filled))
            arrays["filled"] = np.stack(list(result.filled.values()), axis=1).astype(np.int8)
        if result.reference is not None:
            arrays["reference_frame"] = np.array(result.reference)
        for joint, values in result.joints.items():
            arrays.update({f"joint_{joint}__{k}": v for k, v in values.items()})
        write_arrays(path, arrays, overwrite=overwrite)
        return
    columns, header = [result.time], ["time_s"]
    for name, poses in result.poses.items():
        columns += list(poses.matrix[:, :3, 3].T)
        known = np.isfinite(poses.matrix[:, 0, 0])
        quat = np.full((len(known), 4), np.nan)
        if known.any():
            quat[known] = quaternion_from_rotation(poses.matrix[known, :3, :3], scalar_first=True)
        columns += list(quat.T)
        header += [f"{name}_{c}" for c in POSE_COLUMNS]
    for key, value in result.knee.items():
        value = np.asarray(value)
        if value.ndim == 1:
            columns.append(value)
            header.append(f"knee_{key}")
    for key, value in result.forced.items():
        columns.append(np.asarray(value))
        header.append(f"forced_{key}")
    for joint, values in result.joints.items():
        for key, value in values.items():
            columns.append(np.asarray(value))
            header.append(f"joint_{joint}__{key}")
    for name, value in result.filled.items():
        columns.append(np.asarray(value, dtype=float))
        header.append(f"filled_{name}")
    with atomic_path(path, overwrite=overwrite) as tmp:
        np.savetxt(tmp, np.column_stack(columns), delimiter=",", header=",".join(header),
                   comments="", fmt="%.9g")


def _poses(time, matrix, name) -> Poses:
    return Poses(time, matrix, parent="world", child=name)


def read_poses(path) -> Correction:
    """Read POSES.npz or POSES.csv written by `write_poses` (a CSV gives ``method`` "" and its
    9 significant digits); never unpickles."""
    path = Path(path)
    try:
        if _suffix(path) == ".npz":
            arrays = load_arrays(path)
            if "time" not in arrays:
                raise SkelError(f"expected a POSES.npz with 'time', found {sorted(arrays)}",
                                source=path)
            time = arrays["time"]
            poses = {k[len("T_world_"):]: _poses(time, v, k[len("T_world_"):])
                     for k, v in arrays.items() if k.startswith("T_world_")}
            filled = {}
            if "filled" in arrays and "filled_markers" in arrays:
                filled = {str(n): arrays["filled"][:, j]
                          for j, n in enumerate(arrays["filled_markers"])}
            reference = int(arrays["reference_frame"]) if "reference_frame" in arrays else None
            joints = {}
            for key, value in arrays.items():
                if key.startswith("joint_") and "__" in key:
                    joint, series = key[len("joint_"):].split("__", 1)
                    joints.setdefault(joint, {})[series] = value
            return Correction(time, poses, str(arrays.get("method", "")),
                              {k[5:]: v for k, v in arrays.items() if k.startswith("knee_")},
                              {k[7:]: v for k, v in arrays.items() if k.startswith("forced_")},
                              filled, reference, joints)
        if not path.is_file():
            raise SkelError("no such file", source=path)
        with open(path, encoding="utf-8") as handle:
            header = handle.readline().strip().split(",")
        if header[0] != "time_s":
            raise SkelError(f"expected a POSES.csv header starting with time_s, got "
                            f"{header[0]!r}", source=path)
        table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        if table.shape[1] != len(header):
            raise SkelError(f"expected {len(header)} columns as in the header, got "
                            f"{table.shape[1]}", source=path)
        column = dict(zip(header, table.T))
        time = column["time_s"]
        poses, knee, forced, filled, joints = {}, {}, {}, {}, {}
        for key in header[1:]:
            if key.startswith("knee_"):
                knee[key[5:]] = column[key]
            elif key.startswith("forced_"):
                forced[key[7:]] = column[key]
            elif key.startswith("filled_"):
                filled[key[7:]] = column[key].astype(np.int8)
            elif key.startswith("joint_") and "__" in key:
                joint, series = key[len("joint_"):].split("__", 1)
                joints.setdefault(joint, {})[series] = column[key]
            elif key.endswith("_x_mm"):
                name = key[:-len("_x_mm")]
                xyz = np.stack([column[f"{name}_{c}"] for c in POSE_COLUMNS[:3]], axis=1)
                quat = np.stack([column[f"{name}_{c}"] for c in POSE_COLUMNS[3:]], axis=1)
                matrix = np.full((len(time), 4, 4), np.nan)
                known = np.isfinite(quat).all(axis=1) & np.isfinite(xyz).all(axis=1)
                if known.any():
                    matrix[known] = make_transform(
                        rotation_from_quaternion(quat[known], scalar_first=True), xyz[known])
                poses[name] = _poses(time, matrix, name)
        return Correction(time, poses, "", knee, forced, filled, None, joints)
    except KeyError as exc:
        raise SkelError(f"column {exc.args[0]!r} is missing", source=path) from None
    except ValueError as exc:
        raise SkelError(f"not a readable POSES.csv ({' '.join(str(exc).split())})",
                        source=path) from None
    except SkelError as exc:
        if exc.source is None:
            raise SkelError(exc.reason, source=path, field=exc.field) from None
        raise


__all__ = ["write_poses", "read_poses", "POSE_COLUMNS"]
