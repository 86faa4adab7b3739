"""`skel chain`: which MRI marker is which skin marker, the Table 1 chain it gives, and speed.

Correspondence (`skel.mocap.correspond.match_segments`) over 100 sample subjects: for subject
s, the knee phantom of seed s with 16 gadolinium markers placed as a lab's clusters
(`knee_phantom(marker_layout="random")`; on a tiny grid, since the marker centres and the
anatomy do not depend on it), its true bone frames in the scanner (`bones_in_scanner`) and a
2 s knee flexion trial at 30 Hz whose clusters are those markers on the bones (15 mm skin
artefact, 0.3 mm noise), as `write_knee_sample` makes them. The MRI markers are renamed
MRI1..16 in a random order and moved by Gaussian localisation noise of 0, 1 and 2 mm per
coordinate; the clusters are the trial's frame 0 (the scan's extended knee). One more row
family, at 1 mm, scans a shorter slab along the knee's axis that misses the thigh's most
proximal and the shank's most distal marker, once with `match_segments` told the slab
(``inside=``, as `build_from_files` tells it the scan's field of view from labels.nii.gz),
once not (a folder without labels.nii.gz: every unpaired marker costs). Each subject's
outcome: correct (every pair right, the left-out markers unmatched), partial (every pair right,
some marker unmatched that the scan has), refused (SkelError), or wrong (any wrong pair: the
worst outcome, since nothing warns the user). For the refusals, refused_best_right says how
often the best assignment was right all the same (the module's ambiguity threshold switched
off for one more call, `unguarded`), and runner_up_med_mm is
the median residual (Match.runner_up) of the next-best assignment.

For the correct and partial ones, the rigid chain (`segment_chains`, reference 0) with the
noisy MRI centres: rotation error (deg) of ``chains[seg].compose()`` at frame 0 against the
truth ``T_world_seg(0) inv(T_mrglobal_true[seg])``, and the error (mm) of the femoral condyles'
centre (the shank origin in the scanner) carried to the lab; per segment, pooled. The MRI
anatomical frame is the identity: the composed chain does not depend on it, which the bench
checks once against another frame.

Speed: `skel chain` end to end as a user runs it (the console script in a subprocess: start,
read the C3D and the MRI folder, match, frames from the meshes, chains, CHAINS.npz) on the
knee sample of 10,000 frames (100 s at 100 Hz), rigid alone and pct alone, best of 3, target
5 s each; the in-process `build_from_files` for comparison (best of 3), and interval, factor
and global once each (no target). Should the automatic correspondence refuse the sample, the
sample's true map is given (``--marker-map``), the rows say so and the refusal is printed.
The whole bench takes 3-4 minutes on 2 cores, half of it the interval method on 10,000 frames.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path
from typing import NamedTuple

import numpy as np
from common import best_of, report

from skel.errors import SkelError
from skel.geometry import invert_transform, make_transform, rotation_angle_deg, transform_points
from skel.mocap import correspond
from skel.mocap.correspond import match_segments
from skel.pipeline.chains import Registration, build_from_files, segment_chains
from skel.synth.markers import knee_flexion
from skel.synth.mri import MARKER_RADIUS_MM, knee_phantom
from skel.synth.samples import KNEE_SAMPLE_SEGMENTS, bones_in_scanner, write_knee_sample

SUBJECTS = 100
NOISE_MM = (0.0, 1.0, 2.0)
DROP_NOISE_MM = 1.0
# (noise mm, markers out of the scan, match_segments told the field of view)
FAMILIES = [(n, False, False) for n in NOISE_MM] + [(DROP_NOISE_MM, True, True),
                                                    (DROP_NOISE_MM, True, False)]
SEGMENTS = ("thigh", "shank")
TARGET_S = 5.0
# What `skel chain` passes by default to the methods that take options.
CLI_OPTIONS = {"form": "harmonic", "order": 2, "basis": 2}


# -- correspondence and chain accuracy ---------------------------------------------------------

class Subject(NamedTuple):
    centres: np.ndarray             # (16, 3) true marker centres in the scanner, thigh first
    T_mrglobal_true: dict           # segment -> (4, 4) true bone frame in the scanner
    T_mrglobal_knee: np.ndarray     # (4, 4) the phantom's knee frame (z proximal)
    trial: object                   # SyntheticTrial


def subject(seed: int) -> Subject:
    """Phantom marker centres, true bone frames in the scanner, and the trial of one subject."""
    phantom = knee_phantom(seed=seed, scale=0.1, markers=16, marker_layout="random")
    T_mrglobal_true = bones_in_scanner(phantom)
    local = {seg: transform_points(invert_transform(T_mrglobal_true[seg]), part)
             for seg, part in (("thigh", phantom.markers_mm[:8]),
                               ("shank", phantom.markers_mm[8:]))}
    trial = knee_flexion(seed=seed, duration_s=2.0, rate_hz=30.0, max_flexion_deg=60.0,
                         artefact_mm=15.0, noise_mm=0.3, local=local)
    return Subject(phantom.markers_mm, T_mrglobal_true,
                   np.asarray(phantom.params["T_world_knee"], dtype=float), trial)


def scan_markers(case: Subject, noise_mm: float, drop: bool, rng):
    """The MRI markers as `skel mri` would give them: {MRI name: noisy (3,)} in a random order,
    {mocap name: MRI name} of the truth, and the field-of-view test or None.

    With ``drop``, the scan is a slab along the knee's axis that misses the thigh's most
    proximal and the shank's most distal marker (its edges halfway to the next markers); the
    test, as `MriFolder.inside`, holds a marker's radius inside the edges."""
    keep, inside = list(range(len(case.centres))), None
    if drop:
        T_knee_mrglobal = invert_transform(case.T_mrglobal_knee)
        z = transform_points(T_knee_mrglobal, case.centres)[:, 2]
        top, bottom = int(np.argmax(z[:8])), 8 + int(np.argmin(z[8:]))
        keep.remove(top)
        keep.remove(bottom)
        z_hi = 0.5 * (z[top] + z[keep[:7]].max()) - MARKER_RADIUS_MM
        z_lo = 0.5 * (z[bottom] + z[keep[7:]].min()) + MARKER_RADIUS_MM

        def in_slab(points):
            zk = transform_points(T_knee_mrglobal, np.reshape(points, (-1, 3)))[:, 2]
            return (zk > z_lo) & (zk < z_hi)
        inside = in_slab
    order = rng.permutation(keep)
    noisy = case.centres + rng.normal(0.0, noise_mm, case.centres.shape) if noise_mm \
        else case.centres
    mri = {f"MRI{k + 1}": noisy[i] for k, i in enumerate(order)}
    truth = {(f"thigh_{i + 1}" if i < 8 else f"shank_{i - 7}"): f"MRI{k + 1}"
             for k, i in enumerate(order)}
    return mri, truth, inside


def match(clusters, mri, inside):
    """`match_segments` with the scan's field of view (as `build_from_files` gives it from the
    scan's labels), None for all of space."""
    return match_segments(clusters, mri, inside=inside)


def reference_clusters(trial) -> dict:
    return {seg: {n: trial.markers.select([n]).xyz[0, 0] for n in trial.segments[seg]}
            for seg in SEGMENTS}


def chain_errors(trial, T_mrglobal_true, registrations):
    """Rotation error (deg) and condyle-centre error (mm) of each segment's rigid chain at
    frame 0, and the composed chains."""
    segments = {seg: list(trial.segments[seg]) for seg in SEGMENTS}
    chains = segment_chains(trial.markers, segments, registrations, method="rigid", reference=0)
    knee = T_mrglobal_true["shank"][:3, 3]
    rot, point, composed = [], [], {}
    for seg in SEGMENTS:
        T_est = chains[seg].compose().matrix[0]
        T_true = getattr(trial, f"T_world_{seg}").matrix[0] @ invert_transform(
            T_mrglobal_true[seg])
        rot.append(float(rotation_angle_deg(T_est[:3, :3], T_true[:3, :3])))
        point.append(float(np.linalg.norm(transform_points(T_est, knee[None])
                                          - transform_points(T_true, knee[None]))))
        composed[seg] = T_est
    return rot, point, composed


def registrations_for(matches, mri, frame):
    return {seg: Registration(frame, {mocap: mri[name]
                                      for mocap, name in matches[seg].pairs.items()})
            for seg in SEGMENTS}


def unguarded(clusters, mri, inside):
    """What `match_segments` would pick without its ambiguity test (None if it still
    refuses): for one diagnostic call, was a refusal needed?"""
    saved = correspond.AMBIGUITY_LR
    correspond.AMBIGUITY_LR = -np.inf
    try:
        return match(clusters, mri, inside)
    except SkelError:
        return None
    finally:
        correspond.AMBIGUITY_LR = saved


def one_case(seed: int, noise_mm: float, drop: bool, fov: bool, data) -> dict:
    """Outcome of one subject: "outcome", "rot_deg" and "knee_mm" (per segment, if matched
    right), "runner_mm" (the runner-ups' RMS), "best_right" (a refusal whose best assignment
    was right), "seconds" of match_segments, "note". Without ``fov``, `match_segments` is not
    told the scan's field of view (as without labels.nii.gz)."""
    rng = np.random.default_rng([seed, int(10 * noise_mm), int(drop)])
    mri, truth, inside = scan_markers(data, noise_mm, drop, rng)
    if not fov:
        inside = None
    clusters = reference_clusters(data.trial)
    out = {"rot_deg": [], "knee_mm": [], "best_right": False, "note": ""}

    def right(matches):
        return all(truth.get(m) == n for seg in SEGMENTS
                   for m, n in matches[seg].pairs.items())

    start = time.perf_counter()
    try:
        matches = match(clusters, mri, inside)
    except SkelError as exc:
        out["seconds"] = time.perf_counter() - start
        matches = unguarded(clusters, mri, inside)
        out["runner_mm"] = [] if matches is None else \
            [m.runner_up[1] for m in matches.values() if m.runner_up is not None]
        out.update(outcome="refused", note=exc.reason,
                   best_right=matches is not None and right(matches))
        return out
    out["seconds"] = time.perf_counter() - start
    out["runner_mm"] = [m.runner_up[1] for m in matches.values() if m.runner_up is not None]
    found = {m: n for seg in SEGMENTS for m, n in matches[seg].pairs.items()}
    if not right(matches):
        bad = sorted(m for m, n in found.items() if truth.get(m) != n)
        out.update(outcome="wrong", note=f"wrong pairs {bad}")
        return out
    out["outcome"] = "correct" if found == truth else "partial"
    if out["outcome"] == "partial":
        out["note"] = f"unmatched {sorted(set(truth) - set(found))}"
    out["rot_deg"], out["knee_mm"], _ = chain_errors(
        data.trial, data.T_mrglobal_true, registrations_for(matches, mri, np.eye(4)))
    return out


def frame_check(data) -> dict:
    """The composed chain with the identity and with another anatomical frame, on the first
    subject whose markers match at 1 mm noise."""
    c, s = np.cos(0.7), np.sin(0.7)
    other = make_transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
                           @ np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]]),
                           [40.0, -25.0, 110.0])
    for seed, case in enumerate(data):
        mri, _, _ = scan_markers(case, DROP_NOISE_MM, False, np.random.default_rng(seed))
        clusters = reference_clusters(case.trial)
        try:
            matches = match_segments(clusters, mri)
        except SkelError:
            continue
        _, _, eye = chain_errors(case.trial, case.T_mrglobal_true,
                                 registrations_for(matches, mri, np.eye(4)))
        _, _, moved = chain_errors(case.trial, case.T_mrglobal_true,
                                   registrations_for(matches, mri, other))
        return {"subject": seed, "noise_mm": DROP_NOISE_MM,
                "max_rotation_diff_deg": max(float(rotation_angle_deg(eye[g][:3, :3],
                                                                      moved[g][:3, :3]))
                                             for g in SEGMENTS),
                "max_translation_diff_mm": max(float(np.linalg.norm(eye[g][:3, 3]
                                                                    - moved[g][:3, 3]))
                                               for g in SEGMENTS)}
    raise RuntimeError("no subject matched for the frame check")


def correspondence():
    rows, notes = [], []
    data = [subject(seed) for seed in range(SUBJECTS)]
    for noise_mm, drop, fov in FAMILIES:
        counts = dict.fromkeys(("correct", "partial", "refused", "wrong"), 0)
        rot, point, runner, seconds, best_right = [], [], [], [], 0
        for seed in range(SUBJECTS):
            case = one_case(seed, noise_mm, drop, fov, data[seed])
            counts[case["outcome"]] += 1
            best_right += case["best_right"]
            rot += case["rot_deg"]
            point += case["knee_mm"]
            runner += case["runner_mm"]
            seconds.append(case["seconds"])
            if case["note"]:
                notes.append({"subject": seed, "noise_mm": noise_mm, "dropped": drop, "fov": fov,
                              "outcome": case["outcome"], "note": case["note"]})

        def stat(values, q):
            return float(np.percentile(values, q)) if values else float("nan")

        rows.append({"noise_mm": noise_mm, "dropped": "1+1" if drop else "0",
                     "fov_given": ("yes" if fov else "no") if drop else "-",
                     "subjects": SUBJECTS, "correct": counts["correct"],
                     "partial": counts["partial"], "refused": counts["refused"],
                     "refused_best_right": best_right,
                     "wrong": counts["wrong"],
                     "rot_med_deg": stat(rot, 50), "rot_p95_deg": stat(rot, 95),
                     "knee_med_mm": stat(point, 50), "knee_p95_mm": stat(point, 95),
                     "runner_up_med_mm": stat(runner, 50),
                     "match_med_s": float(np.median(seconds))})
    return rows, notes, frame_check(data), impostors(data)


def impostors(data, noise_mm: float = 1.0) -> dict:
    """Each subject's clusters against the next subject's scan (another person's markers of
    the same kind): every acceptance is a wrong registration, the worst outcome."""
    rng = np.random.default_rng(7)
    accepted = {"both": 0, "one": 0}
    for seed in range(SUBJECTS):
        other = data[(seed + 1) % SUBJECTS]
        mri, _, _ = scan_markers(other, noise_mm, False, rng)
        clusters = reference_clusters(data[seed].trial)
        one = 0
        for seg in SEGMENTS:
            try:
                match_segments({seg: clusters[seg]}, mri)
                one += 1
            except SkelError:
                pass
        accepted["one"] += one
        try:
            match_segments(clusters, mri)
            accepted["both"] += 1
        except SkelError:
            pass
    return {"noise_mm": noise_mm, "subjects": SUBJECTS,
            "segments_alone_accepted": accepted["one"], "segment_tries": 2 * SUBJECTS,
            "both_segments_accepted": accepted["both"]}


# -- speed of skel chain ---------------------------------------------------------------------------

def skel_command() -> list[str]:
    """`skel` as a user runs it: the console script of this environment, else the module."""
    script = Path(sys.executable).parent / "skel"
    if script.is_file():
        return [str(script)]
    found = shutil.which("skel")
    return [found] if found else [sys.executable, "-m", "skel.cli"]


def speed():
    """Rows of timings, and the refusal of the automatic correspondence on the sample (None if
    it matched; the sample's true map, ``--marker-map``, is then used so that the timing is
    of the same work apart from the search)."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_chain_") as tmp:
        paths = write_knee_sample(tmp, mri_folder=True, rate_hz=100.0, duration_s=100.0)
        frames = 10_000
        segments = [f"{seg}={','.join(names)}" for seg, names in KNEE_SAMPLE_SEGMENTS.items()]
        out = Path(tmp) / "CHAINS.npz"
        # markers.csv of the sample: MRI1..16 = thigh 1-8, then shank 1-8
        names = KNEE_SAMPLE_SEGMENTS["thigh"] + KNEE_SAMPLE_SEGMENTS["shank"]
        truth_map = {mocap: f"MRI{i + 1}" for i, mocap in enumerate(names)}
        try:
            build_from_files(paths["trial"], paths["mri"], KNEE_SAMPLE_SEGMENTS,
                             methods=("rigid",))
            refusal, marker_map = None, None
        except SkelError as exc:
            refusal, marker_map = exc.reason, truth_map
        pairs = "auto" if marker_map is None else "--marker-map (auto refused)"

        def run_cli(method):
            args = [*skel_command(), "chain", str(paths["trial"]), "--mri", str(paths["mri"]),
                    *(f"--segment={s}" for s in segments), "--methods", method,
                    "--out", str(out), "--overwrite"]
            if marker_map:
                args.append("--marker-map=" + ",".join(f"{mri}={mocap}"
                                                       for mocap, mri in marker_map.items()))
            done = subprocess.run(args, capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"skel chain --methods {method} failed: {done.stderr}")

        def run_lib(method):
            build_from_files(paths["trial"], paths["mri"], KNEE_SAMPLE_SEGMENTS,
                             methods=(method,), marker_map=marker_map, **CLI_OPTIONS)

        for how, run, methods, repeat in (("skel chain (subprocess)", run_cli, ("rigid", "pct"), 3),
                                          ("build_from_files", run_lib, ("rigid", "pct"), 3),
                                          ("build_from_files", run_lib,
                                           ("interval", "factor", "global"), 1)):
            for method in methods:
                seconds = best_of(partial(run, method), repeat=repeat)
                target = how.startswith("skel chain")
                rows.append({"how": how, "method": method, "frames": frames, "pairs": pairs,
                             "seconds": float(seconds),
                             "runs": "best of 3" if repeat == 3 else "once",
                             "target_s": TARGET_S if target else "-",
                             "met": ("yes" if seconds <= TARGET_S else "NO") if target
                             else "-"})
    return rows, refusal


def main() -> None:
    start = time.perf_counter()
    rows, notes, check, wrong = correspondence()
    report("chain_correspondence",
           f"MRI marker <-> skin marker correspondence over {SUBJECTS} sample subjects (16 "
           "markers, random clusters), MRI centres with Gaussian noise per coordinate; dropped "
           "1+1 = the thigh's most proximal and the shank's most distal marker outside a "
           "shorter scan; rigid chain at frame 0: rotation error (deg) and femoral condyle "
           "centre error (mm), thigh and shank pooled",
           rows, notes=notes, frame_check=check)
    report("chain_frame_check", "The composed chain does not depend on the MRI anatomical "
           "frame: identity against another frame (difference of compose() at frame 0)",
           [check])
    report("chain_impostors", "Another subject's scan: each subject's clusters matched to the "
           "next subject's MRI markers (1 mm noise); an acceptance is a wrong registration",
           [wrong])
    for note in notes[:10]:
        print(f"- subject {note['subject']}, noise {note['noise_mm']} mm"
              f"{', dropped' if note['dropped'] else ''}"
              f"{', field of view given' if note['fov'] else ''}: {note['outcome']}: "
              f"{note['note'][:160]}")
    if notes:
        print()
    print(f"(correspondence: {time.perf_counter() - start:.1f} s)\n", flush=True)
    rows, refusal = speed()
    report("chain_speed", "skel chain on a 10,000-frame knee trial (100 s at 100 Hz, 16 "
           "markers) with a perfect skel mri folder: end to end as a user runs it, and the "
           "in-process build_from_files", rows, sample_refusal=refusal)
    if refusal:
        print(f"- the knee sample's automatic correspondence was refused: {refusal}\n")


if __name__ == "__main__":
    main()
