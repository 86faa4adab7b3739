"""`skel batch` over 200 generated trials of 2000 frames: one process, the local pool, a
2-worker Dask LocalCluster.

Trials: Skel's gait generator (`skel.synth.markers.gait`, thigh and shank clusters of 8 markers,
skin artefact, 0.5 mm noise, 100 Hz, 20 cycles = 2000 frames), each with three gaps of 0.1-0.5 s
in random markers, written as C3D files of 20 subjects x 10 trials. Every run is the `skel`
command a user types, in a fresh process (start-up included):

    skel batch TRIALS --out OUT --method pct --fill-gaps 0.5 --lowpass 6 --outputs npz,csv \
        --segment thigh=... --segment shank=... [--workers 1 | --workers 2 | --scheduler ADDR]

Wall time of each; the speed-up over one process (target >= 1.7x on 2 cores); whether every
output equals the one-process run's, array by array; and a second run of the pool, which finds
every job done (the resume). The Dask cluster is started before its timing starts.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import report

from skel.io.c3d import write_c3d
from skel.synth.markers import gait

SUBJECTS, TRIALS, CYCLES, RATE = 20, 10, 20, 100.0
SKEL = str(Path(sys.executable).with_name("skel"))


def make_trials(folder: Path) -> list[str]:
    names = None
    for s in range(SUBJECTS):
        (folder / f"S{s + 1:02d}").mkdir(parents=True)
        for t in range(TRIALS):
            seed = 1000 * s + t
            trial = gait(seed=seed, cycles=CYCLES, cycle_s=1.0, rate_hz=RATE)
            rng = np.random.default_rng(seed)
            xyz = trial.markers.xyz.copy()
            for _ in range(3):
                length = int(rng.uniform(0.1, 0.5) * RATE)
                start = int(rng.integers(RATE, len(xyz) - length - RATE))
                xyz[start:start + length, rng.integers(xyz.shape[1])] = np.nan
            markers = type(trial.markers)(trial.markers.names, trial.markers.time, xyz)
            write_c3d(folder / f"S{s + 1:02d}" / f"walk_{t:02d}.c3d", markers)
            names = trial.segments
    return [arg for seg, labels in names.items()
            for arg in ("--segment", f"{seg}={','.join(labels)}")]


def run(trials: Path, out: Path, segments: list[str], *how: str) -> float:
    argv = [SKEL, "batch", str(trials), "--out", str(out), "--method", "pct",
            "--fill-gaps", "0.5", "--lowpass", "6", "--outputs", "npz,csv", *segments, *how]
    start = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode not in (0, 1):
        raise SystemExit(f"skel batch failed ({done.returncode}):\n{done.stderr}")
    print(f"{' '.join(how)}: {seconds:.1f} s", flush=True)
    return seconds


def same(a: Path, b: Path) -> tuple[int, int]:
    """(files compared, files that differ) between two outputs folders' NPZ files."""
    compared = differ = 0
    for path in sorted(a.rglob("*.npz")):
        compared += 1
        with np.load(path, allow_pickle=False) as x, \
                np.load(b / path.relative_to(a), allow_pickle=False) as y:
            if x.files != y.files or any(not np.array_equal(
                    x[k], y[k], equal_nan=x[k].dtype.kind in "fc") for k in x.files):
                differ += 1
    return compared, differ


def statuses(out: Path) -> dict[str, int]:
    import csv

    with open(out / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return {s: sum(r["status"] == s for r in rows) for s in {r["status"] for r in rows}}


def main() -> None:
    from distributed import LocalCluster

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        start = time.perf_counter()
        segments = make_trials(tmp / "trials")
        print(f"generated {SUBJECTS * TRIALS} trials in {time.perf_counter() - start:.0f} s",
              flush=True)
        rows = []
        one = run(tmp / "trials", tmp / "one", segments, "--workers", "1")
        rows.append({"run": "one process (--workers 1)", "seconds": one, "speed-up": 1.0,
                     "jobs": str(statuses(tmp / "one")), "outputs equal one process": "-"})
        pool = run(tmp / "trials", tmp / "pool", segments, "--workers", str(os.cpu_count()))
        n, bad = same(tmp / "one", tmp / "pool")
        rows.append({"run": f"local pool ({os.cpu_count()} workers)", "seconds": pool,
                     "speed-up": one / pool, "jobs": str(statuses(tmp / "pool")),
                     "outputs equal one process": f"{n - bad}/{n}"})
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                          dashboard_address=None) as cluster:
            dask = run(tmp / "trials", tmp / "dask", segments, "--scheduler",
                       cluster.scheduler_address)
        n, bad = same(tmp / "one", tmp / "dask")
        rows.append({"run": "Dask LocalCluster (2 workers x 1 thread)", "seconds": dask,
                     "speed-up": one / dask, "jobs": str(statuses(tmp / "dask")),
                     "outputs equal one process": f"{n - bad}/{n}"})
        again = run(tmp / "trials", tmp / "pool", segments, "--workers", str(os.cpu_count()))
        rows.append({"run": "local pool again (resume: nothing left to do)", "seconds": again,
                     "speed-up": one / again, "jobs": str(statuses(tmp / "pool")),
                     "outputs equal one process": "-"})
    report("batch", f"skel batch over {SUBJECTS * TRIALS} generated trials of "
           f"{int(CYCLES * RATE)} frames (pct, gaps filled, 6 Hz low-pass, NPZ + CSV), "
           f"{os.cpu_count()} cores, wall time including start-up", rows)


if __name__ == "__main__":
    main()
