"""Files OpenSim reads: joint angles as a motion file (``.mot``) and markers as TRC in OpenSim's
axes.

**MOT** (OpenSim's Storage format, version 1): a header of ``name``, ``version=1``,
``nRows=N``, ``nColumns=C`` (time included) and ``inDegrees=yes``, ended by ``endheader``. Then a
tab-separated row of column labels starting with ``time``, and N rows of numbers. Angles are in
degrees, time in seconds.

**Axes.** OpenSim's ground frame has X forward, Y up and Z to the right. These are ISB's anterior,
proximal and right, so lab coordinates are turned by the lab's axes (``--lab-axes``, as for the knee
angles). TRC files keep mm in their ``Units`` field, which OpenSim reads and converts.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SkelError
from ..types import Markers
from .atomic import atomic_path

_DIGITS = "%.10g"


def write_mot(path, time, columns: dict[str, np.ndarray], *, name: str = "skel",
              overwrite: bool = False) -> None:
    """Write ``columns`` (each (N,), degrees) against ``time`` (N,) seconds as an OpenSim .mot."""
    path = Path(path)
    time = np.asarray(time, dtype=float)
    labels = list(columns)
    bad = [c for c in labels + [name] if not c or any(ch in c for ch in "\t\n\r ")]
    if bad:
        raise SkelError(f"column labels cannot be empty or hold spaces, tabs or line breaks: "
                        f"{bad}", source=path, field="columns")
    table = [time] + [np.asarray(columns[c], dtype=float) for c in labels]
    if any(v.shape != time.shape for v in table):
        raise SkelError(f"expected every column of shape {time.shape}", source=path,
                        field="columns")
    header = [name, "version=1", f"nRows={len(time)}", f"nColumns={len(table)}",
              "inDegrees=yes", "endheader", "\t".join(["time"] + labels)]
    row = "\t".join([_DIGITS] * len(table))
    data = np.column_stack(table)
    with atomic_path(path, overwrite=overwrite) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            f.write("\n".join(header) + "\n")
            f.write("".join(row % tuple(r) + "\n" for r in data.tolist()))


def to_opensim_axes(xyz: np.ndarray, lab_axes_matrix: np.ndarray) -> np.ndarray:
    """Lab coordinates (..., 3) -> OpenSim's (X forward, Y up, Z right), same units.

    ``lab_axes_matrix`` (3, 3): its columns are the lab's forward, up and right directions in lab
    coordinates (`skel.mocap.kinematics.axes_matrix` of ``--lab-axes``).
    """
    M = np.asarray(lab_axes_matrix, dtype=float)
    if M.shape != (3, 3) or not np.allclose(M.T @ M, np.eye(3)) or np.linalg.det(M) < 0:
        raise SkelError("expected a rotation (3, 3) of the lab's axes", field="lab_axes")
    return np.asarray(xyz, dtype=float) @ M


def write_opensim_trc(path, markers: Markers, lab_axes_matrix: np.ndarray, *,
                      overwrite: bool = False) -> None:
    """Markers in OpenSim's axes (`to_opensim_axes`) as TRC in mm."""
    from .trc import write_trc

    write_trc(Path(path), Markers(markers.names, markers.time,
                                  to_opensim_axes(markers.xyz, lab_axes_matrix)),
              overwrite=overwrite)


__all__ = ["to_opensim_axes", "write_mot", "write_opensim_trc"]
