"""How long a newcomer waits: each demo stage, the test suite, the tracker against plain LK,
`skel mri` and `skel nrsfm --basis auto`, for this checkout and optionally another one.

    python bench/bench_speed.py                         # this checkout
    python bench/bench_speed.py --before /tmp/old       # another checkout too (e.g. a worktree
                                                        # of an earlier commit), same machine
    python bench/bench_speed.py --parts mri,track       # some parts only

Each part of each checkout runs in a Python of its own whose `skel` and `skel_study` are that
checkout's (links on PYTHONPATH), so "before" and "after" go through the same steps on the same
machine in one run. Parts and targets (issue 25):

- ``mri``: `skel mri` on a semi-synthetic DESS scan of the OAI grid (160 x 384 x 384, made by
  `skel.synth.mri.dess_from_labels` from the real label map 9099363, template 9014797 as
  `bench_mri.py`) and on the same knee on a 512 x 512 x 120 grid (the label map resampled to it,
  then the same image model); target <= 60 s and <= 90 s;
- ``track``: the shoe of `bench_track.py` (500 frames, 30 reliable + 80 edge features): the
  tracker (rank auto) against plain pyramidal LK on the same frames; target <= 3x;
- ``nrsfm``: `skel nrsfm --basis auto` against `--basis K` at the K it chose, on the standard
  sequence stretch (370 frames, 41 points); target <= 10x;
- ``tests``: `make test`'s pytest command (two processes), wall time; target <= 6 min;
- ``demo``: `skel demo` into an empty folder, each stage and the whole run; target <= 8 min with
  the set-up (the set-up is not measured here: CI's log has it).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DATA = Path(os.environ.get("SKEL_DATA", ROOT.parent / "shared" / "data"))
PARTS = ("mri", "track", "nrsfm", "tests", "demo")
TARGETS = {"skel mri, OAI grid (s)": 60.0, "skel mri, 512 x 512 x 120 (s)": 90.0,
           "tracker / plain LK": 3.0, "nrsfm auto / one fit": 10.0,
           "make test (s)": 360.0, "skel demo, whole run (s)": 480.0}


# --- the measurements, run in a Python whose skel is the checkout's ------------------------------

def _mri_inputs(folder: Path) -> dict:
    import numpy as np
    from scipy import ndimage

    from skel.io import write_volume
    from skel.synth.mri import dess_from_labels
    from skel.types import Volume
    from skel_study.study import mri as study_mri

    template_labels = study_mri.oai_labels(DATA, "9014797_00m")
    subject_labels = study_mri.oai_labels(DATA, "9099363_00m")
    # the subject's knee on a 512 x 512 x 120 grid over the same field of view
    old, new = np.array(subject_labels.shape), np.array((120, 512, 512))
    scale = old / new
    affine = np.array(subject_labels.affine, float)
    fine = affine.copy()
    fine[:3, :3] = affine[:3, :3] * scale
    fine[:3, 3] = affine[:3, :3] @ (0.5 * scale - 0.5) + affine[:3, 3]   # same voxel corners
    big = ndimage.affine_transform(np.asarray(subject_labels.data), np.diag(scale),
                                   offset=0.5 * scale - 0.5, output_shape=tuple(new), order=0)
    files = {"template": folder / "template.nii.gz", "labels": folder / "labels.nii.gz",
             "oai": folder / "subject_oai.nii.gz", "512": folder / "subject_512.nii.gz"}
    write_volume(files["template"], dess_from_labels(template_labels, seed=1))
    write_volume(files["labels"], template_labels)
    write_volume(files["oai"], dess_from_labels(subject_labels, seed=2))
    write_volume(files["512"], dess_from_labels(Volume(big, fine), seed=2))
    return files


def _skel(*argv) -> tuple[float, dict]:
    """``skel ARGV --json`` in this process: seconds and its report."""
    import contextlib
    import io

    from skel.cli import main

    stdout = io.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stdout(stdout):
        code = main([str(a) for a in argv] + ["--json"])
    seconds = time.perf_counter() - start
    if code != 0:
        raise SystemExit(f"skel {argv[0]} failed ({code}): {stdout.getvalue()[-2000:]}")
    print(f"    skel {argv[0]}: {seconds:.1f} s", file=sys.stderr, flush=True)
    return seconds, json.loads(stdout.getvalue())


def measure_mri() -> dict:
    with tempfile.TemporaryDirectory() as folder:
        files = _mri_inputs(Path(folder))
        out = {}
        for name, title in (("oai", "skel mri, OAI grid (s)"),
                            ("512", "skel mri, 512 x 512 x 120 (s)")):
            out[title], _ = _skel("mri", files[name], "--template-scan", files["template"],
                                  "--template-labels", files["labels"],
                                  "--out", Path(folder) / f"out_{name}")
    return out


def measure_track() -> dict:
    import numpy as np

    from skel.pipeline.track import read_video, track
    from skel.synth.video import video, write_video
    from skel.track.lk import pyramidal_lk
    from skel_study.study.video import tracking_rms_px as rms

    sc = video("shoe", frames=500, cameras=1, seed=0)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "shoe.avi"
        write_video(path, sc.frames[0], fps=sc.fps)
        frames = read_video(path)[0]
    start = time.perf_counter()
    plain = pyramidal_lk(frames, sc.uv[0, 0])[0][None]
    plain_s = time.perf_counter() - start
    start = time.perf_counter()
    result = track([frames], list(sc.uv[:, 0]), rank=None, kind=sc.kind, fps=sc.fps)
    track_s = time.perf_counter() - start
    rel, seen = sc.reliable, sc.visible
    where = seen & result.visible
    return {"plain LK, shoe (s)": plain_s, "tracker, shoe (s)": track_s,
            "tracker / plain LK": track_s / plain_s,
            "tracker reliable px (where seen)": rms(result.uv[:, :, rel], sc.uv[:, :, rel],
                                                    where[:, :, rel]),
            "tracker edge px (where seen)": rms(result.uv[:, :, ~rel], sc.uv[:, :, ~rel],
                                                where[:, :, ~rel]),
            "plain LK edge px": rms(plain[:, :, ~rel], sc.uv[:, :, ~rel], seen[:, :, ~rel]),
            "tracker seen %": 100 * float(np.mean(result.visible[seen]))}


def measure_nrsfm() -> dict:
    import numpy as np

    from skel.io.tracks import write_tracks
    from skel_study.study.video import load_sequence

    uv, _ = load_sequence("stretch", DATA)
    with tempfile.TemporaryDirectory() as folder:
        tracks = Path(folder) / "stretch.npz"
        write_tracks(tracks, uv, np.ones(uv.shape[:3], bool))
        auto_s, report = _skel("nrsfm", tracks, "--basis", "auto", "--out",
                               Path(folder) / "auto.npz")
        k = int(report["basis"])
        one_s, _ = _skel("nrsfm", tracks, "--basis", k, "--out", Path(folder) / "fixed.npz")
    return {"nrsfm auto, stretch (s)": auto_s, "nrsfm K chosen": k,
            "nrsfm one fit at that K (s)": one_s, "nrsfm auto / one fit": auto_s / one_s}


def measure_tests() -> dict:
    start = time.perf_counter()
    run = subprocess.run([sys.executable, "-m", "pytest", "-n", "2", "--dist", "loadgroup",
                          "-q", "-p", "no:cacheprovider"], cwd=os.getcwd(),
                         capture_output=True, text=True)
    seconds = time.perf_counter() - start
    last = (run.stdout.strip().splitlines() or ["?"])[-1]
    return {"make test (s)": seconds, "make test result": re.sub(r"=+", "", last).strip()}


def measure_demo() -> dict:
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        run = subprocess.run([sys.executable, "-m", "skel_study.demo", "--out", folder],
                             cwd=os.getcwd(), capture_output=True, text=True)
        seconds = time.perf_counter() - start
        if run.returncode != 0:
            raise SystemExit(f"skel demo failed: {run.stderr[-2000:]}")
        out = {"skel demo, whole run (s)": seconds}
        for record in sorted((Path(folder) / ".stages").glob("*.json")):
            out[f"demo: {record.stem} (s)"] = json.loads(record.read_text())["seconds"]
    return out


# --- the driver ---------------------------------------------------------------------------------

def run_part(checkout: Path, part: str, links: Path) -> dict:
    """``part`` measured in a fresh Python whose skel and skel_study are ``checkout``'s."""
    links.mkdir(exist_ok=True)
    for name, folder in (("skel", "core"), ("skel_study", "sample_scenes")):
        link = links / name
        if not link.exists():
            link.symlink_to(checkout / folder)
    env = dict(os.environ, PYTHONPATH=f"{links}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
               SKEL_DATA=str(DATA))
    run = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--measure", part],
                         cwd=checkout, env=env, capture_output=True, text=True)
    lines = [line for line in run.stdout.splitlines() if line.startswith("RESULT ")]
    if run.returncode != 0 or not lines:
        raise SystemExit(f"{part} in {checkout} failed: {run.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, help="another checkout to measure first")
    parser.add_argument("--parts", default=",".join(PARTS), help="comma-separated: " +
                        ", ".join(PARTS))
    parser.add_argument("--measure", choices=PARTS, help=argparse.SUPPRESS)
    # run by bench/run_all.py, whose own arguments are not ours: the defaults
    args = parser.parse_args(sys.argv[1:] if Path(sys.argv[0]).name == Path(__file__).name
                             else [])
    if args.measure:
        print("RESULT " + json.dumps(globals()[f"measure_{args.measure}"]()), flush=True)
        return 0
    sys.path.insert(0, str(HERE))
    from common import report

    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        parser.error(f"unknown part(s) {unknown}; expected some of {', '.join(PARTS)}")
    trees = ([("before", args.before.resolve())] if args.before else []) + [("after", ROOT)]
    figures: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as links:
        for label, checkout in trees:
            for part in parts:
                print(f"  {label}: {part} ...", flush=True)
                for what, value in run_part(checkout, part, Path(links) / label).items():
                    figures.setdefault(what, {})[label] = value
    rows = [{"what": what, **({"before": values.get("before", "")} if args.before else {}),
             "after": values.get("after", ""), "target": TARGETS.get(what, "")}
            for what, values in figures.items()]
    report("speed", "Speed: demo stages, test suite, tracker, skel mri, nrsfm auto (2 cores)",
           rows, before=str(args.before) if args.before else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
