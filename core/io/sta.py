"""Skin-marker trials with a bone reference in the ISB soft-tissue-artefact sharing format.

The format of the ISB STA project (Cereatti et al. 2017, J Biomech, "Standardization proposal of
soft tissue artefact description for data sharing in human motion measurements"): one MATLAB file
per lab and task, top key ``dataSample_<LAB>_<task>`` with ``info`` (``sampling_frequency`` among
free-text fields) and ``subjNN.trialNN.<segment>``, each segment with

* ``gRa`` (F, 9): the bone's anatomical frame in the lab, row-major 3 x 3 rotation, from pins or
  fluoroscopy;
* ``gta`` (F, 3): its origin, mm;
* ``mrk.<name>`` (F, 3): each skin marker in that anatomical frame, mm.

Lab positions of the markers are ``G = R m + t``. Read with ``scipy.io.loadmat`` (MATLAB arrays,
never pickles). Units: mm and seconds.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import SkelError


@dataclass
class StaSegment:
    """One segment of one trial: the reference's bone poses and the skin markers in the lab."""

    trial: str            # "<file stem without dataSample_>/<subject>/<trial>"
    name: str             # "R_thigh", "L_shank", ...
    rate_hz: float
    T_world_anat: np.ndarray   # (F, 4, 4) the bone's anatomical frame (NaN frames where unknown)
    marker_names: tuple
    xyz: np.ndarray            # (F, M, 3) markers in the lab, mm, NaN where unknown

    @property
    def kind(self) -> str:
        return self.name.split("_", 1)[-1].lower()   # "thigh" or "shank"

    @property
    def side(self) -> str:
        return "left" if self.name.upper().startswith("L") else "right"

    @property
    def subject(self) -> str:
        """'UNIBO_stepUp/subj01/trial01' -> 'UNIBO/subj01': one lab's subject over its tasks."""
        lab_task, subject, _ = self.trial.split("/")
        return f"{lab_task.split('_')[0]}/{subject}"

    def reference_frame(self) -> int:
        """The first frame where the pose and every marker are known."""
        ok = np.isfinite(self.xyz).all(axis=(1, 2)) & np.isfinite(self.T_world_anat).all((1, 2))
        if not ok.any():
            raise SkelError(f"{self.trial} {self.name}: no frame with the bone and every marker "
                            "known", field="reference")
        return int(np.argmax(ok))


def _rate(info) -> float:
    """The rate of the synchronised data: the last "<number> Hz" of a free-text field
    ("60 Hz downsample to 30Hz" -> 30)."""
    text = str(info.get("sampling_frequency", "")) if isinstance(info, dict) else ""
    found = re.findall(r"(\d+(?:\.\d+)?)\s*Hz", text)
    return float(found[-1]) if found else float("nan")


def _array(value, shape_tail, path, field):
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise SkelError("expected a numeric array", source=path, field=field) from None
    if arr.ndim != 2 or arr.shape[1] != shape_tail:
        raise SkelError(f"expected an array of shape (F, {shape_tail}), got {arr.shape}",
                        source=path, field=field)
    return arr


def read_sta(path) -> list[StaSegment]:
    """Every thigh and shank with markers in one ISB STA file, for every subject and trial."""
    from scipy.io import loadmat

    path = Path(path)
    try:
        top = loadmat(path, simplify_cells=True)
    except Exception as exc:   # noqa: BLE001 - scipy's reader raises anything on a corrupt file
        # (MatReadError, ValueError, IndexError on a short header, ...): all mean "unreadable".
        raise SkelError(f"cannot read a MATLAB file: {exc}", source=path) from None
    keys = [k for k in top if not k.startswith("__")]
    if len(keys) != 1 or not isinstance(top[keys[0]], dict):
        raise SkelError(f"expected one top-level struct (dataSample_<LAB>_<task>), got "
                        f"{keys}", source=path)
    data = top[keys[0]]
    rate = _rate(data.get("info", {}))
    segments = []
    for subject, trials in data.items():
        if not (subject.startswith("subj") and isinstance(trials, dict)):
            continue
        for trial, segs in trials.items():
            if not (trial.startswith("trial") and isinstance(segs, dict)):
                continue
            for seg_name, seg in segs.items():
                if not isinstance(seg, dict) or "mrk" not in seg or not any(
                        s in seg_name.lower() for s in ("thigh", "shank")):
                    continue
                where = f"{keys[0]}.{subject}.{trial}.{seg_name}"
                for name in ("gRa", "gta"):
                    if name not in seg:
                        raise SkelError("expected the bone's pose", source=path,
                                        field=f"{where}.{name}")
                R = _array(seg["gRa"], 9, path, f"{where}.gRa").reshape(-1, 3, 3)
                t = _array(seg["gta"], 3, path, f"{where}.gta")
                if len(t) != len(R) or not isinstance(seg["mrk"], dict) or not seg["mrk"]:
                    raise SkelError(f"expected gta and markers for each of the {len(R)} frames",
                                    source=path, field=f"{where}")
                T = np.zeros((len(R), 4, 4))
                T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, t, 1.0
                T[~np.isfinite(T).all(axis=(1, 2))] = np.nan
                names = tuple(seg["mrk"])
                local = np.stack([_array(seg["mrk"][n], 3, path, f"{where}.mrk.{n}")
                                  for n in names], axis=1)
                if len(local) != len(R):
                    raise SkelError(f"expected {len(R)} frames of markers, got {len(local)}",
                                    source=path, field=f"{where}.mrk")
                xyz = np.einsum("fij,fmj->fmi", R, local) + t[:, None]
                segments.append(StaSegment(f"{path.stem.removeprefix('dataSample_')}/"
                                           f"{subject}/{trial}", seg_name, rate, T, names, xyz))
    return segments


def read_sta_folder(folder) -> list[StaSegment]:
    """Every segment of every ``*.mat`` file of ``folder`` (an empty list if it holds none)."""
    return [seg for path in sorted(Path(folder).glob("*.mat")) for seg in read_sta(path)]


def trial_pairs(segments) -> list[tuple[str, StaSegment, StaSegment]]:
    """``(trial, thigh, shank)`` for every trial with both segments, in the order read."""
    by_trial = {}
    for seg in segments:
        by_trial.setdefault(seg.trial, {})[seg.kind] = seg
    return [(trial, p["thigh"], p["shank"]) for trial, p in by_trial.items()
            if set(p) == {"thigh", "shank"}]


__all__ = ["StaSegment", "read_sta", "read_sta_folder", "trial_pairs"]
