"""Load: `skel correct` on 100,000 frames x 40 markers and `skel nrsfm` on 50,000 frames x 110
points (two cameras: with one, bmm's rotation search is about 15x slower, 18-32 s per 1,000
frames), each at three lengths, as separate processes: wall time, peak resident memory (RSS of
the process, from wait4), and the time per 1,000 frames (constant when the time is linear in the
number of frames).

    python bench/bench_load.py
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import report  # noqa: E402
from skel.io import write_markers  # noqa: E402
from skel.synth.nrsfm import scene  # noqa: E402
from skel.types import Markers  # noqa: E402

CORRECT_FRAMES = (25_000, 50_000, 100_000)
NRSFM_FRAMES = (12_500, 25_000, 50_000)
SEGMENTS = 5           # x 8 markers = 40 markers
POINTS = 110


def _smooth_rotations(n: int, rng, key_every: int = 100) -> np.ndarray:
    keys = np.arange(0, n + key_every, key_every)
    slerp = Slerp(keys, Rotation.random(len(keys), random_state=rng))
    return slerp(np.arange(n)).as_matrix()


def trial(n: int, seed: int = 0) -> Markers:
    """Five rigid clusters of 8 markers, each moving smoothly, 100 Hz, with 2 mm of skin noise."""
    rng = np.random.default_rng(seed)
    xyz = np.empty((n, SEGMENTS * 8, 3))
    for s in range(SEGMENTS):
        while True:      # principal moments 20% apart: the cluster frame is well defined
            local = rng.normal(0.0, [60.0, 30.0, 15.0], (8, 3))
            moments = np.linalg.eigvalsh(np.cov((local - local.mean(axis=0)).T))
            if np.all(np.diff(moments) > 0.2 * moments[-1]):
                break
        R = _smooth_rotations(n, rng)
        t = np.cumsum(rng.normal(0.0, 1.0, (n, 3)), axis=0) + [0.0, 0.0, 900.0]
        xyz[:, 8 * s:8 * s + 8] = np.einsum("nij,mj->nmi", R, local) + t[:, None]
    xyz += rng.normal(0.0, 2.0, xyz.shape)
    names = [f"S{s}M{m}" for s in range(SEGMENTS) for m in range(8)]
    return Markers(names, np.arange(n) / 100.0, xyz)


def tracks(n: int, path: Path, seed: int = 1) -> None:
    """The synthetic torso (110 points, K = 4 deformation) seen by a rig of two cameras, 0.5 px
    noise: the scene of bench_nrsfm's speed rows, made longer."""
    sc = scene("torso", frames=n, points=POINTS, cameras=2, noise_px=0.5, seed=seed)
    np.savez(path, uv=sc.uv, visible=sc.visible)


def run(argv: list[str]) -> tuple[float, float]:
    """Wall seconds and peak RSS (GB) of ``skel argv`` as its own process."""
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "skel.cli", *argv], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    seconds = time.perf_counter() - start
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"skel {' '.join(argv[:2])} failed: {proc.stderr.read().decode()}")
    return seconds, usage.ru_maxrss / 1024 ** 2          # ru_maxrss is in kB on Linux


def main(parts=("correct", "nrsfm")) -> None:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        segments = [arg for s in range(SEGMENTS) for arg in
                    ("--segment", f"seg{s}=" + ",".join(f"S{s}M{m}" for m in range(8)))]
        for n in CORRECT_FRAMES if "correct" in parts else ():
            path = tmp / f"trial_{n}.trc"          # C3D stops at 65,535 frames
            write_markers(path, trial(n))
            for method in ("rigid", "pct"):
                seconds, rss = run(["correct", str(path), *segments, "--method", method,
                                    "--out", str(tmp / f"poses_{n}_{method}.npz")])
                rows.append({"command": f"correct --method {method}", "frames": n,
                             "size": "40 markers", "seconds": seconds,
                             "s_per_1000_frames": 1000 * seconds / n, "peak_rss_gb": rss})
        for n in NRSFM_FRAMES if "nrsfm" in parts else ():
            path = tmp / f"tracks_{n}.npz"
            tracks(n, path)
            seconds, rss = run(["nrsfm", str(path), "--basis", "4", "--out",
                                str(tmp / f"shapes_{n}.npz")])
            rows.append({"command": "nrsfm --basis 4", "frames": n,
                         "size": f"{POINTS} points, 2 cameras",
                         "seconds": seconds, "s_per_1000_frames": 1000 * seconds / n,
                         "peak_rss_gb": rss})
    memory_gb = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / 1024 ** 3
    report("load", f"Load: separate skel processes, wall time and peak RSS (machine memory "
           f"{memory_gb:.0f} GB); linear in frames when s_per_1000_frames is constant", rows,
           machine_memory_gb=memory_gb)


if __name__ == "__main__":
    # `python bench/bench_load.py nrsfm` runs one part; run_all's own arguments select nothing
    chosen = tuple(a for a in sys.argv[1:] if a in ("correct", "nrsfm"))
    main(chosen or ("correct", "nrsfm"))
