"""Loader of the ISB soft-tissue-artefact samples (``<data>/sta_isb``; Cereatti et al. 2017).

Each segment of each trial gives the bone's anatomical frame in the lab from pins or
fluoroscopy (``gRa`` row-major rotations, ``gta`` origins in mm) and skin markers expressed in
that anatomical frame (``mrk.<name>``). Lab positions of the markers are G = R m + t.

Used by the study's ``sta_pins`` section and by bench/sta.py (one loader for both).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class StaSegment:
    trial: str            # "<file stem>/<subject>/<trial>"
    name: str             # "R_thigh", "L_shank", ...
    rate_hz: float
    T_world_anat: np.ndarray   # (F, 4, 4) the pins' bone pose (NaN frames where unknown)
    marker_names: tuple
    xyz: np.ndarray            # (F, M, 3) markers in the lab, mm, NaN where unknown

    @property
    def kind(self) -> str:
        return self.name.split("_", 1)[-1].lower()   # "thigh" or "shank"

    def reference_frame(self) -> int:
        """The first frame where the pose and every marker are known."""
        ok = np.isfinite(self.xyz).all(axis=(1, 2)) & np.isfinite(self.T_world_anat).all((1, 2))
        if not ok.any():
            raise ValueError(f"{self.trial} {self.name}: no complete frame")
        return int(np.argmax(ok))


def _rate(info) -> float:
    """The rate of the synchronised data: the last "<number> Hz" of a free-text field
    ("60 Hz downsample to 30Hz" -> 30)."""
    text = str(info.get("sampling_frequency", "")) if isinstance(info, dict) else ""
    found = re.findall(r"(\d+(?:\.\d+)?)\s*Hz", text)
    return float(found[-1]) if found else float("nan")


def load(folder) -> list[StaSegment]:
    """Every thigh and shank segment with markers in every ``*.mat`` file of ``folder``, for
    every subject and trial (an empty list if the folder holds none)."""
    from scipy.io import loadmat

    segments = []
    for path in sorted(Path(folder).glob("*.mat")):
        top = loadmat(path, simplify_cells=True)
        top = top[next(k for k in top if not k.startswith("__"))]
        rate = _rate(top.get("info", {}))
        for subject, trials in top.items():
            if not subject.startswith("subj"):
                continue
            for trial, segs in trials.items():
                if not trial.startswith("trial"):
                    continue
                for seg_name, seg in segs.items():
                    if not isinstance(seg, dict) or "mrk" not in seg or not any(
                            s in seg_name.lower() for s in ("thigh", "shank")):
                        continue
                    R = np.asarray(seg["gRa"], float).reshape(-1, 3, 3)
                    t = np.asarray(seg["gta"], float)
                    T = np.zeros((len(R), 4, 4))
                    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, t, 1.0
                    T[~np.isfinite(T).all(axis=(1, 2))] = np.nan
                    names = tuple(seg["mrk"])
                    local = np.stack([np.asarray(seg["mrk"][n], float) for n in names], axis=1)
                    xyz = np.einsum("fij,fmj->fmi", R, local) + t[:, None]
                    segments.append(StaSegment(f"{path.stem.removeprefix('dataSample_')}/"
                                               f"{subject}/{trial}", seg_name, rate, T, names,
                                               xyz))
    return segments


__all__ = ["StaSegment", "load"]
