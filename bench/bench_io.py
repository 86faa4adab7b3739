"""File formats: read and write speed for long marker trials, and the real DICOM series.

A trial of 40 markers with 2% of samples unseen; C3D is capped at 65,535 frames by its 16-bit
frame counter (as ezc3d reads and writes it), so it is timed at 60,000 frames.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from common import best_of, report
from skel.io import read_markers, read_volume, read_npz, write_markers, write_npz
from skel.types import Markers


def trial(frames: int, markers: int = 40, seed: int = 0) -> Markers:
    rng = np.random.default_rng(seed)
    xyz = np.cumsum(rng.normal(size=(frames, markers, 3)), axis=0) + 500.0
    xyz[rng.random((frames, markers)) < 0.02] = np.nan
    return Markers([f"m{i}" for i in range(markers)], np.arange(frames) / 100.0, xyz)


def main() -> None:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for suffix, frames in ((".c3d", 60_000), (".trc", 100_000), (".npz", 100_000)):
            markers = trial(frames)
            path = Path(tmp) / f"trial{suffix}"
            write = write_npz if suffix == ".npz" else write_markers
            read = read_npz if suffix == ".npz" else read_markers
            write_s = best_of(lambda: write(path, markers, overwrite=True), repeat=2)
            read_s = best_of(lambda: read(path), repeat=2)
            back = read(path)
            err = np.nanmax(np.abs(back.xyz - markers.xyz))
            rows.append({"format": suffix[1:], "frames": frames, "markers": 40,
                         "write_s": write_s, "read_s": read_s,
                         "MB": os.path.getsize(path) / 1e6, "max_roundtrip_err_mm": float(err),
                         "gaps_kept": bool(np.array_equal(np.isnan(back.xyz),
                                                          np.isnan(markers.xyz)))})
    report("io_markers", "Marker files: 40 markers, 2% gaps", rows)

    dicom = Path(os.environ.get("SKEL_DATA", Path(__file__).resolve().parents[2] / "shared" /
                                "data")) / "knee_mri_dess" / "dicom_echo1"
    if dicom.is_dir():
        start = time.perf_counter()
        volume = read_volume(dicom)
        seconds = time.perf_counter() - start
        report("io_dicom", "Real DICOM series (first read, cold cache possible)",
               [{"series": "knee_mri_dess/dicom_echo1", "shape": "x".join(map(str, volume.shape)),
                 "read_s": seconds}])
    else:
        print(f"(no DICOM benchmark: {dicom} not found)\n")


if __name__ == "__main__":
    main()
