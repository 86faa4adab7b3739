"""The `skel` command: thin, every subcommand calls skel.pipeline.

Exit codes: 0 success, 1 some jobs of `skel batch` failed, 2 bad input or usage (one line on stderr; the traceback only with
--debug), 130 interrupted (SIGINT), 143 terminated (SIGTERM); an interrupted write leaves the
previous output as it was and no temporary file.

With --json every command prints one JSON object on stdout instead of its text: ``command``,
``ok``, ``exit_code``, ``warnings`` and what the command made (``outputs`` and its figures); on
bad input ``error``, ``source`` and ``field``. Commands put their figures in ``args.report``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import threading
import warnings
from pathlib import Path

from . import __version__
from .errors import SkelError


def _refuse_existing(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise SkelError("exists already; pass --overwrite to replace it", source=path)


# Set by `main` for --quiet: progress bars stay off.
_QUIET = False


class _Bar:
    """A tqdm bar on stderr for a progress callback ``(*step, done, total)``; ``describe(*step)``
    names the step. A new total starts a new bar; leaving the ``with`` block ends its line, so
    an error message that follows has a line of its own."""

    def __init__(self, describe):
        from tqdm import tqdm

        self.tqdm, self.describe, self.bar = tqdm, describe, None

    def __call__(self, *args):
        *step, done, total = args
        what = self.describe(*step)
        if self.bar is None or self.bar.total != total:
            self.close()
            # disable=None: no bar when stderr is not a terminal (a log, a pipe, a batch job).
            self.bar = self.tqdm(total=total, desc=what, file=sys.stderr, dynamic_ncols=True,
                                 disable=True if _QUIET else None)
        self.bar.set_description_str(what, refresh=False)
        self.bar.update(done - self.bar.n)
        if done >= total:
            self.close()

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _info(args) -> int:
    from .pipeline.info import describe, format_description

    files = []
    for path in args.files:
        files.append(describe(path))
        print(format_description(files[-1]))
    args.report.update(files=files)
    return 0


def _correct(args) -> int:
    from .pipeline.correct import (
        check_output,
        check_segments,
        condition_markers,
        correct,
        parse_segments,
        write_correction,
    )
    from .pipeline.markers import load_markers

    segments = parse_segments(args.segment)
    for out in args.out:
        check_output(out)
        _refuse_existing(Path(out), args.overwrite)       # before the work, not after it
    markers = load_markers(args.markers)
    check_segments(markers, segments, args.markers)
    flags = {}
    if args.fill_gaps is not None or args.lowpass is not None:
        # Here rather than inside `correct`: the .trc output carries these markers' posture.
        markers, flags = condition_markers(markers, segments, fill_gap_s=args.fill_gaps,
                                           lowpass_hz=args.lowpass)
    options = {"form": args.form, "order": args.order, "basis": args.basis,
               "period_s": args.period}
    if args.method == "global":
        options.update(inner=args.inner, joint=args.joint)
    if args.method == "model" or (args.method == "global" and args.inner == "model"):
        options.update(artefact_model=args.artefact_model)
    result = correct(markers, segments, reference=args.reference, method=args.method,
                     side=args.side, lab_axes=args.lab_axes, angles=args.angles, **options)
    result.filled = flags
    import numpy as np

    args.report.update(
        outputs=[str(out) for out in args.out], frames=len(result.time), method=args.method,
        reference_frame=int(result.reference),
        frames_without_pose={seg: int(np.isnan(T.matrix[:, 0, 0]).sum())
                             for seg, T in result.poses.items()})
    if args.reference == "auto":
        print(f"reference: frame {result.reference} (t = {markers.time[result.reference]:.3f} "
              "s), the first where every segment's cluster is complete")
    if result.filled:
        from .mocap.gaps import MISSING, RIGID, SPLINE

        flags = np.stack(list(result.filled.values()))
        counts = {"filled_rigid": int((flags == RIGID).sum()),
                  "filled_spline": int((flags == SPLINE).sum()),
                  "still_missing": int((flags == MISSING).sum())}
        args.report.update(counts)
        print(f"gaps of at most {args.fill_gaps:g} s filled: {counts['filled_rigid']} samples "
              f"from the cluster's rigid body, {counts['filled_spline']} by spline; "
              f"{counts['still_missing']} still missing (flags in the output)")
    for out in args.out:
        write_correction(out, result, overwrite=args.overwrite, markers=markers,
                         segments=segments, reference=args.reference, lab_axes=args.lab_axes)
        print(f"wrote {out}: {len(result.time)} frames, segments {', '.join(result.poses)} "
              f"({args.method})")
    return 0


def _learn_artefact(args) -> int:
    from .io.sta import read_sta, read_sta_folder
    from .mocap.artefact import DOFS, learn_from_pins

    out = Path(args.out)
    _refuse_existing(out, args.overwrite)
    segments = []
    for source in args.pins:
        path = Path(source)
        if not path.exists():
            raise SkelError("not found", source=path)
        segments += read_sta_folder(path) if path.is_dir() else read_sta(path)
    model = learn_from_pins(segments, {"data": [str(Path(p).resolve()) for p in args.pins],
                                       "learned_by": "skel learn-artefact"})
    model.save(out, overwrite=args.overwrite)
    print(f"wrote {out}: {len(model.provenance['trials'])} trials of "
          f"{len(model.provenance['subjects'])} subjects")
    for seg in model.slope:
        slopes = ", ".join(f"{name} {100 * b:+.3g} +- {100 * sd:.2g}" for name, b, sd in
                           zip(DOFS, model.slope[seg], model.slope_sd[seg]))
        print(f"  {seg} per 100 deg of flexion: {slopes}")
    args.report.update(outputs=[str(out)], trials=len(model.provenance["trials"]),
                       subjects=len(model.provenance["subjects"]),
                       slope_per_100_deg={seg: dict(zip(DOFS, (100 * v).tolist()))
                                          for seg, v in model.slope.items()})
    return 0


def _chain(args) -> int:
    from .mocap.correspond import parse_marker_map
    from .pipeline.chains import build_from_files, parse_methods, write_study
    from .pipeline.correct import parse_segments

    segments = parse_segments(args.segment)
    methods = parse_methods(args.methods)
    _refuse_existing(args.out, args.overwrite)       # before the work, not after it
    options = {"form": args.form, "order": args.order, "basis": args.basis,
               "artefact_model": args.artefact_model}
    with _Bar(lambda what: f"chain: {what}") as progress:
        study, report = build_from_files(
            args.trial, args.mri, segments, reference=args.reference, methods=methods,
            landmarks=args.landmarks, marker_map=parse_marker_map(args.marker_map),
            side=args.side, progress=progress, **options)
    write_study(args.out, study, overwrite=args.overwrite)
    for seg, found in report.items():
        pairs = ", ".join(f"{mri}={mocap}" for mocap, mri in found["pairs"].items())
        left = f"; not in the scan: {', '.join(found['unmatched'])}" if found["unmatched"] \
            else ""
        print(f"{seg} ({found['bone']}): {pairs}; registration RMS {found['rms_mm']:.2f} mm"
              f"{left}\n  frame: {found['frame']}")
    import numpy as np

    flexion_range = {}
    for method, knee in study.knee.items():
        flexion = knee["flexion_deg"]
        seen = np.isfinite(flexion)
        flexion_range[method] = [float(np.min(flexion[seen])), float(np.max(flexion[seen]))] \
            if seen.any() else None
        span = f"{np.min(flexion[seen]):.1f} to {np.max(flexion[seen]):.1f} deg" if seen.any() \
            else "no frame"
        print(f"{method}: knee flexion {span}")
    args.report.update(outputs=[str(args.out)], frames=len(study.time),
                       segments=list(study.segments), methods=list(study.methods),
                       registration_rms_mm={seg: found["rms_mm"] for seg, found in
                                            report.items()},
                       knee_flexion_range_deg=flexion_range)
    print(f"wrote {args.out}: {len(study.time)} frames, segments {', '.join(study.segments)}, "
          f"methods {', '.join(study.methods)}")
    return 0


def _calibrate(args) -> int:
    from .pipeline.cameras import calibrate_sources, write_calibration

    _refuse_existing(args.out, args.overwrite)       # before the work, not after it

    with _Bar(lambda camera: f"calibrate: camera {camera + 1}/{len(args.sources)}, frame") \
            as progress:
        cal = calibrate_sources(args.sources, args.board, origin_frame=args.origin_frame,
                                refine_intrinsics=not args.fixed_intrinsics, progress=progress)
    write_calibration(args.out, cal, board_spec=args.board, overwrite=args.overwrite)
    views = ", ".join(f"{c.name} {n}" for c, n in zip(cal.cameras, cal.n_views))
    print(f"wrote {args.out}: {len(cal.cameras)} cameras (boards found: {views}), "
          f"reprojection RMS {cal.rms_px:.3g} px, lab frame = {cal.lab_frame}")
    args.report.update(outputs=[str(args.out)], cameras=[c.name for c in cal.cameras],
                       boards_found=[int(n) for n in cal.n_views], rms_px=float(cal.rms_px),
                       lab_frame=str(cal.lab_frame))
    return 0


def _match(args) -> int:
    import numpy as np

    from .pipeline.cameras import load_rig, match, read_tracks_of_rig, write_matched

    _refuse_existing(args.out, args.overwrite)       # before the work, not after it
    cameras = load_rig(args.rig)
    tracks, source = read_tracks_of_rig(args.tracks)
    uv, vis, m = match(tracks, cameras, threshold_px=args.threshold, source=source,
                       frames=_rig_frames(args, cameras, tracks))
    write_matched(args.out, uv, vis, m, overwrite=args.overwrite)
    median = float(np.nanmedian(m.score_px)) if len(m.score_px) else float("nan")
    print(f"wrote {args.out}: {m.index.shape[1]} matched points, median score {median:.3g} px")
    args.report.update(outputs=[str(args.out)], matched_points=int(m.index.shape[1]),
                       median_score_px=median)
    return 0


FRAMES_HELP = ("the videos the tracks came from (one video or folder of images per camera, "
               "in the rig's order): adds the patches' appearance to the matching, and leaves "
               "out the frames where a matched track disagrees with the other cameras")


def _rig_frames(args, cameras, tracks):
    """The cameras' frames of ``--frames`` (None without), checked against the rig and the
    tracks."""
    if not args.frames:
        return None
    from .pipeline.cameras import read_frames_of_rig

    return read_frames_of_rig(args.frames, cameras, tracks.n_frames)


def _triangulate(args) -> int:
    import numpy as np

    from .pipeline.cameras import (calibrated_pipeline, drop_outliers, load_rig, match,
                                   read_tracks_of_rig, triangulate, write_lab_shapes,
                                   write_points)

    if (args.basis is None) != (args.shapes is None):
        raise SkelError("expected --basis K and --shapes SHAPES.npz together",
                        field="--basis" if args.basis is None else "--shapes")
    if args.basis is not None and args.basis < 1:
        raise SkelError(f"expected at least 1 basis shape, got {args.basis}", field="--basis")
    _refuse_existing(args.out, args.overwrite)       # before the work, not after it
    if args.shapes is not None:
        _refuse_existing(args.shapes, args.overwrite)
    cameras = load_rig(args.rig)
    tracks, source = read_tracks_of_rig(args.tracks)
    if args.match:
        uv, vis, _ = match(tracks, cameras, threshold_px=args.threshold, source=source,
                           frames=_rig_frames(args, cameras, tracks))
    elif args.frames:
        raise SkelError("--frames is used by the matching: give --match too", field="--frames")
    else:
        from .cameras.triangulate import check_tracks_for_rig
        uv, vis = check_tracks_for_rig(cameras, tracks.uv, tracks.visible, source=source)
    limit = args.max_reprojection if args.max_reprojection > 0 else None
    if args.basis is not None:
        res = calibrated_pipeline(cameras, uv, vis, k=args.basis, matched=True,
                                  max_reprojection_px=limit)
        result = res.triangulation
    else:
        result = drop_outliers(triangulate(cameras, uv, vis), limit)
    write_points(args.out, result, overwrite=args.overwrite)
    if args.basis is not None:
        write_lab_shapes(args.shapes, res.shapes, overwrite=args.overwrite)
        print(f"wrote {args.shapes}: K = {args.basis} basis shapes, fit RMS "
              f"{res.shapes.rms_mm:.3g} mm, in the lab frame")
    ok = np.isfinite(result.reprojection_px)
    median = float(np.median(result.reprojection_px[ok])) if ok.any() else float("nan")
    print(f"wrote {args.out}: {result.xyz.shape[0]} frames x {result.xyz.shape[1]} points, "
          f"{ok.mean():.0%} triangulated, median reprojection {median:.3g} px")
    args.report.update(outputs=[str(args.out)] + ([str(args.shapes)] if args.shapes else []),
                       frames=int(result.xyz.shape[0]), points=int(result.xyz.shape[1]),
                       triangulated=float(ok.mean()), median_reprojection_px=median)
    if args.basis is not None:
        args.report.update(basis=args.basis, fit_rms_mm=float(res.shapes.rms_mm))
    return 0


def _nrsfm(args) -> int:
    from .pipeline.nrsfm import candidate_ks, parse_basis, read_tracks, reconstruct, write_shapes

    k = parse_basis(args.basis)
    if args.max_basis < 1:
        raise SkelError(f"expected at least 1, got {args.max_basis}", field="--max-basis")
    _refuse_existing(args.out, args.overwrite)       # before the work, not after it
    tracks = read_tracks(args.tracks)

    ks = candidate_ks(args.method, tracks, args.max_basis)
    with _Bar(lambda: "choosing K: fit") as progress:
        result, curve = reconstruct(tracks, basis=k, method=args.method, ks=ks,
                                    progress=progress)
    write_shapes(args.out, result, curve, overwrite=args.overwrite)
    n_cam, n_frames, n_points = tracks.n_cameras, tracks.n_frames, tracks.n_points
    chosen = f" (chosen by held-out prediction from K = {curve.ks.min()}..{curve.ks.max()})" \
        if curve is not None else ""
    print(f"wrote {args.out}: {n_frames} frames x {n_points} points, {n_cam} camera(s), "
          f"K = {result.shapes.k}{chosen}, {args.method}, residual {result.residual_px:.3g} px")
    args.report.update(outputs=[str(args.out)], frames=int(n_frames), points=int(n_points),
                       cameras=int(n_cam), basis=int(result.shapes.k), method=args.method,
                       residual_px=float(result.residual_px),
                       basis_chosen=curve is not None)
    return 0


def _addon_package():
    """The Skel extension package of this checkout (the folder holding core and skel_addon),
    loaded under its own name; `skel render` drives Blender through it."""
    import importlib
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    if not ((root / "__init__.py").is_file() and (root / "skel_addon").is_dir()):
        raise SkelError("needs the Blender extension (skel_addon) next to core, as in a Skel "
                        "checkout; or run `blender -b -P skel_addon/batch.py -- ...`",
                        field="render")
    name = "skel_render_ext"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            name, root / "__init__.py", submodule_search_locations=[str(root)])
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return importlib.import_module(f"{name}.skel_addon.batch")


def _render(args) -> int:
    # core never imports bpy: the add-on's batch module does; here only a clear error when the
    # module is missing (users of core alone need not have Blender).
    import importlib.util

    if importlib.util.find_spec("bpy") is None:
        raise SkelError("needs Blender's Python module: pip install bpy (the version of your "
                        "Blender, for Python 3.11), or run blender -b -P skel_addon/batch.py "
                        "-- ...", field="render")
    code = _addon_package().run(args)
    args.report.update(outputs=[str(args.out)])
    return code


def _mri(args) -> int:
    from .io import read_volume
    from .pipeline.mri import STRUCTURES, segment_knee, write_outputs

    _refuse_existing(args.out, args.overwrite)       # before the work, not after it
    if args.markers is not None and args.markers < 1:
        raise SkelError(f"expected at least 1 marker, got {args.markers}", field="--markers")
    subject = read_volume(args.subject)
    template = read_volume(args.template_scan)
    labels = read_volume(args.template_labels)

    with _Bar(lambda step: f"mri: {step:<22}") as progress:
        result = segment_knee(subject, template, labels, markers=args.markers,
                              mirror_template=args.mirror_template,
                              registration=args.registration, progress=progress)
    write_outputs(args.out, result, overwrite=args.overwrite)
    found = [name for name in STRUCTURES.values() if name in result.meshes]
    print(f"wrote {args.out}: labels.nii.gz, {len(found)} structures ({', '.join(found)}), "
          f"{len(result.markers_mm)} markers")
    check = result.registration["check"]
    print("registration check: template and grown bone overlap by Dice " + ", ".join(
        f"{name} {value:.2f}" for name, value in check["dice"].items()))
    args.report.update(outputs=[str(args.out)], structures=found,
                       markers=len(result.markers_mm),
                       registration_dice={k: float(v) for k, v in check["dice"].items()},
                       registration_check_passed=bool(check["passed"]))
    if not check["passed"]:
        print(f"skel: error: {args.out}/registration_check.png: {check['message']}",
              file=sys.stderr)
        return 3
    return 0


def _track(args) -> int:
    from dataclasses import replace

    import numpy as np

    from .pipeline.track import (auto_features, read_features, read_video, track, write_overlay,
                                 write_tracks)

    if args.rank.strip().lower() == "auto":
        rank = None
    else:
        try:
            rank = int(args.rank)
        except ValueError:
            raise SkelError(f"expected a rank or 'auto', got {args.rank!r}",
                            field="--rank") from None
        if rank < 1:
            raise SkelError(f"expected at least 1, got {rank}", field="--rank")
    outputs = [args.out] + ([args.overlay] if args.overlay is not None else [])
    for out in outputs:   # before the work, not after it
        _refuse_existing(out, args.overwrite)
    if args.overlay is not None and args.overlay.suffix.lower() != ".mp4":
        raise SkelError(f"expected an .mp4 file, got {args.overlay.suffix or '(none)'!r}",
                        source=args.overlay)
    videos, fps = zip(*(read_video(path) for path in args.videos))
    shapes = {v.shape for v in videos}
    if len(shapes) > 1:
        raise SkelError(f"expected videos of the same frames and size, got {sorted(shapes)}",
                        field="VIDEO")
    sources = args.features or ["auto"]
    if len(sources) == 1 and len(videos) > 1 and sources[0] != "auto":
        raise SkelError(f"expected one --features file per video ({len(videos)}), row i the "
                        "same feature in every video", field="--features")
    if len(sources) != len(videos):
        raise SkelError(f"expected {len(videos)} --features (one per video), got "
                        f"{len(sources)}", field="--features")
    if "auto" in sources:
        if len(videos) > 1:
            raise SkelError("'auto' finds features in one video only; give a FILE.csv per "
                            "video (the same features, row by row)", field="--features")
        xy, kind = auto_features(videos[0][0], reliable=args.reliable, edge=args.edge)
        features = [xy]
    else:
        read = [read_features(path) for path in sources]
        features = [xy for xy, _ in read]
        kind = read[0][1]

    with _Bar(lambda step: f"track: {step}") as progress:
        result = track(videos, features, rank=rank, kind=kind, window=args.window,
                       refresh=args.refresh, fps=fps[0], progress=progress)
    if args.visible == "all":   # the low-rank fill counts as seen
        result = replace(result, visible=np.ones_like(result.visible))
    empty = int((~result.visible.any(axis=(0, 2))).sum())
    if empty:
        warnings.warn(f"{empty} frame(s) have no feature seen; skel nrsfm needs at least one "
                      "per frame (--visible all passes the low-rank fill as seen)")
    write_tracks(args.out, result, overwrite=args.overwrite)
    if args.overlay is not None:
        write_overlay(args.overlay, videos, result, overwrite=args.overwrite)
    n_cam, n_frames, n_points = result.visible.shape
    reliable = int((result.kind == "reliable").sum())
    print(f"wrote {args.out}: {n_frames} frames x {n_points} features ({reliable} reliable, "
          f"{n_points - reliable} edge), {n_cam} camera(s), rank {result.rank}, "
          f"{100 * result.visible.mean():.0f}% seen"
          + (f"; overlay {args.overlay}" if args.overlay is not None else ""))
    args.report.update(outputs=[str(p) for p in outputs], frames=int(n_frames),
                       features=int(n_points), reliable=reliable, cameras=int(n_cam),
                       rank=int(result.rank), seen=float(result.visible.mean()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="skel", description="Skel: bone motion from MRI, skin markers and video.")
    parser.add_argument("--version", action="version", version=f"skel {__version__}")
    parser.add_argument("--debug", action="store_true",
                        help="show the full traceback when something goes wrong")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    info = commands.add_parser(
        "info", help="say what a file holds",
        description="Say what a file holds: markers (names, frames, rate, units, gaps per "
                    "marker) for C3D/TRC; shape, spacing, orientation and value range for "
                    "NIfTI or a DICOM folder; vertex and face counts and bounds for "
                    "PLY/STL/OBJ; the container in a Skel NPZ.")
    info.add_argument("files", nargs="+", metavar="FILE", help="file or DICOM folder")
    info.set_defaults(func=_info)

    corr = commands.add_parser(
        "correct", help="bone poses from skin markers, corrected for skin motion",
        description="Bone poses of each segment's marker cluster by a rigid fit (Spoor & "
                    "Veldpaus), the point cluster technique (with or without mass "
                    "redistribution), interval deformation or homogeneous factorisation; or "
                    "'global': a thigh and a shank together with a knee joint model "
                    "(functional knee centre and flexion axis from the trial); or 'model': "
                    "a thigh and a shank corrected by an artefact model driven by knee "
                    "flexion, learned from bone-pin trials (alone, or inside 'global' with "
                    "--inner model). The "
                    "bone frame is the cluster frame in the reference posture. Writes NPZ "
                    "(time, T_world_<segment> (N, 4, 4) in mm) and/or CSV.")
    corr.add_argument("markers", metavar="MARKERS", help="C3D or TRC trial")
    corr.add_argument("--segment", action="append", required=True, metavar="NAME=M1,M2,...",
                      help="a segment and its markers (at least 3); repeat per segment")
    corr.add_argument("--reference", default="0", metavar="FRAME|auto|FILE",
                      help="reference posture: a frame index of the trial (default 0), 'auto' "
                           "(the first frame where every segment's cluster is complete) or a "
                           "static trial file whose mean posture is used")
    corr.add_argument("--fill-gaps", type=float, default=None, metavar="SECONDS",
                      help="fill gaps of at most this long before the correction: from the "
                           "cluster's rigid body (the segment's other markers), else by cubic "
                           "spline; every filled sample is flagged in the output")
    corr.add_argument("--lowpass", type=float, default=None, metavar="HZ",
                      help="low-pass the markers before the correction: zero-lag 4th-order "
                           "Butterworth with this -3 dB cut-off (after any gap filling)")
    corr.add_argument("--method", default="rigid",
                      choices=["rigid", "pct", "pct-mass", "interval", "factor", "global",
                               "model"])
    corr.add_argument("--inner", default="rigid",
                      choices=["rigid", "pct", "pct-mass", "interval", "factor", "model"],
                      help="with --method global: each segment's own fit inside the knee model "
                           "(model: the artefact model, its learned scatter the prior's weight)")
    corr.add_argument("--artefact-model", default=None, metavar="MODEL.json",
                      help="with --method model or --inner model: an artefact model file "
                           "(default: the packaged one, learned from the ISB bone-pin trials)")
    corr.add_argument("--joint", default="hinge", choices=["hinge", "spherical"],
                      help="with --method global: the knee model (centre with 5 mm laxity, "
                           "plus for hinge a flexion axis with 5 deg laxity)")
    corr.add_argument("--form", default="harmonic", choices=["harmonic", "poly", "flexion"],
                      help="functional form of the interval deformation")
    corr.add_argument("--order", type=int, default=2,
                      help="harmonics or polynomial order of the interval deformation")
    corr.add_argument("--period", type=float, default=None, metavar="SECONDS",
                      help="cycle time of the harmonic form (default: the trial's duration)")
    corr.add_argument("--basis", type=int, default=2, metavar="K",
                      help="number of basis shapes of the factorisation")
    corr.add_argument("--side", default="right", choices=["right", "left"],
                      help="which knee, for the sign of adduction and rotation")
    corr.add_argument("--lab-axes", default="x,z,-y", metavar="ANT,UP,RIGHT",
                      help="lab axes pointing anterior, up and to the subject's right in the "
                           "reference posture (default x,z,-y: X forward, Z up); knee angles "
                           "are measured from that posture")
    corr.add_argument("--angles", action="append", default=None,
                      metavar="JOINT=PROXIMAL,DISTAL[:left|right]",
                      help="joint angles of two named segments (e.g. knee=thigh,shank or "
                           "elbow=arm,forearm:left), Grood & Suntay's joint coordinate system "
                           "with the proximal segment's z and the distal segment's y axes, "
                           "measured from the reference posture; repeat per joint")
    corr.add_argument("--out", action="append", required=True,
                      metavar="POSES.npz|.csv|ANGLES.mot|MARKERS.trc",
                      help="output file by suffix: poses (.npz, .csv), the angles for OpenSim "
                           "(.mot, degrees) or the bone-embedded virtual markers for OpenSim "
                           "(.trc, OpenSim's axes, mm); repeat for several")
    corr.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    corr.set_defaults(func=_correct)

    learn = commands.add_parser(
        "learn-artefact", help="an artefact model for `skel correct --method model`, from "
                               "bone-pin trials",
        description="Learn the knee-flexion-driven artefact model of `skel correct --method "
                    "model` from trials with a bone reference (pins or fluoroscopy) in the ISB "
                    "soft-tissue-artefact format (Cereatti et al. 2017: MATLAB files with gRa, "
                    "gta and mrk per segment). Trials of one lab's subject count as one "
                    "subject. Writes MODEL.json (slopes, their scatter, the trials used).")
    learn.add_argument("pins", nargs="+", metavar="FILE_OR_FOLDER",
                       help="ISB STA .mat files, or folders of them")
    learn.add_argument("--out", required=True, metavar="MODEL.json", help="the model file")
    learn.add_argument("--overwrite", action="store_true", help="replace an existing file")
    learn.set_defaults(func=_learn_artefact)

    chain = commands.add_parser(
        "chain", help="Table 1 chains of a trial and a knee MRI (CHAINS.npz for Blender)",
        description="Join a skin-marker trial to what `skel mri` found for the same subject: "
                    "each MRI marker matched to its skin marker (the cluster's constellation in "
                    "the reference posture, by a rigid fit over the possible pairings), the "
                    "femur's and tibia's anatomical frames from their meshes (or LANDMARKS.csv)"
                    ", and the five links of Table 1 (MRI global -> MRI anatomical -> MRI "
                    "markers -> mocap markers -> mocap global) for every correction method, "
                    "with the knee angles (Grood & Suntay). Writes CHAINS.npz for the add-on's "
                    "Import Chains and `skel render`.")
    chain.add_argument("trial", type=Path, metavar="TRIAL", help="C3D or TRC trial")
    chain.add_argument("--mri", type=Path, required=True, metavar="DIR",
                       help="the output folder of `skel mri` (markers.csv, femur.ply, ...)")
    chain.add_argument("--segment", action="append", required=True, metavar="NAME=M1,M2,...",
                       help="thigh (or femur) and shank (or tibia) with their markers")
    chain.add_argument("--reference", type=int, default=0, metavar="FRAME",
                       help="frame of the trial in the scan's posture (default 0)")
    chain.add_argument("--methods", default="rigid,pct,interval,factor,global",
                       metavar="M1,M2,...",
                       help="correction methods (default: rigid,pct,interval,factor,global; "
                            "'model' adds the artefact model driven by knee flexion, in the "
                            "MRI's anatomical axes)")
    chain.add_argument("--artefact-model", default=None, metavar="MODEL.json",
                       help="with the model method: an artefact model file (default: the "
                            "packaged one)")
    chain.add_argument("--landmarks", type=Path, default=None, metavar="LANDMARKS.csv",
                       help="named points name,x,y,z (scanner frame, mm): medial_epicondyle, "
                            "lateral_epicondyle, hip_centre, medial_condyle, lateral_condyle, "
                            "medial_malleolus, lateral_malleolus; override the mesh frames")
    chain.add_argument("--marker-map", action="append", metavar="MRI1=M1,...",
                       help="which MRI marker is which skin marker, instead of finding it")
    chain.add_argument("--side", default="right", choices=["right", "left"])
    chain.add_argument("--form", default="harmonic", choices=["harmonic", "poly"],
                       help="functional form of the interval deformation")
    chain.add_argument("--order", type=int, default=2,
                       help="harmonics or polynomial order of the interval deformation")
    chain.add_argument("--basis", type=int, default=2, metavar="K",
                       help="number of basis shapes of the factorisation")
    chain.add_argument("--out", type=Path, required=True, metavar="CHAINS.npz")
    chain.add_argument("--overwrite", action="store_true", help="replace an existing output")
    chain.set_defaults(func=_chain)

    render = commands.add_parser(
        "render", help="a headless MP4 of a chain study or a reconstruction (Blender)",
        description="Build a Blender scene with the add-on's scene code and render it "
                    "headless: knee flexion in the tibia's frame from an anterior and a lateral "
                    "view side by side (Figure 3), or reconstructed shapes over their ground "
                    "truth (Figures 5-8). Saves VIDEO.blend beside the video. Needs the bpy "
                    "module.")
    from .pipeline.render_args import add_render_arguments
    add_render_arguments(render)
    render.set_defaults(func=_render)

    # Commands of other installed packages (the study's `skel demo`): entry points of the
    # group "skel.commands", each a function that adds its parser to ``commands``.
    from importlib.metadata import entry_points

    for command in entry_points(group="skel.commands"):
        command.load()(commands)

    nrsfm = commands.add_parser(
        "nrsfm", help="non-rigid 3D shapes from image tracks",
        description="Non-rigid structure from motion: the 3D shape of every frame as a "
                    "combination of K basis shapes, from 2D tracks of one camera or a fixed rig "
                    "of uncalibrated cameras (scaled orthographic). TRACKS.npz holds 'uv' "
                    "(C, F, P, 2) or (F, P, 2) pixels and optionally 'visible' (C, F, P).")
    nrsfm.add_argument("tracks", type=Path, metavar="TRACKS.npz", help="the image tracks")
    nrsfm.add_argument("--basis", default="auto", metavar="K|auto",
                       help="number of basis shapes, or 'auto' to choose it by held-out "
                            "prediction of hidden entries (default)")
    nrsfm.add_argument("--method", default="bmm", choices=["bmm", "bregler"],
                       help="bmm: Dai, Li & He 2012 (prior-free, default); bregler: Bregler, "
                            "Hertzmann & Biermann 2000 with refinement")
    nrsfm.add_argument("--max-basis", type=int, default=8, metavar="K",
                       help="largest K tried by --basis auto (default 8)")
    nrsfm.add_argument("--out", type=Path, required=True, metavar="SHAPES.npz",
                       help="output: points, rotations, translations, basis, coeffs")
    nrsfm.add_argument("--overwrite", action="store_true", help="replace an existing output")
    nrsfm.set_defaults(func=_nrsfm)

    trk = commands.add_parser(
        "track", help="image tracks of features in video (Lucas-Kanade, rank constraint)",
        description="Track features through one video, or several videos of a fixed camera "
                    "rig: well-textured ('reliable') features with affine Lucas-Kanade, then "
                    "every feature, including those on 1D edges, with the rank-constrained "
                    "multi-frame flow (Torresani et al. 2001). Writes TRACKS.npz for skel nrsfm "
                    "('uv' (C, F, P, 2) in the order of the features, 'visible', 'kind').")
    trk.add_argument("videos", nargs="+", type=Path, metavar="VIDEO",
                     help="video file(s) OpenCV can read, or folders of images (one frame "
                          "each, in name order), the same frames in each")
    trk.add_argument("--features", action="append", metavar="auto|FILE.csv",
                     help="'auto' (one video), or per video a CSV with header x,y (pixels in "
                          "its first frame; optional column kind: reliable|edge)")
    trk.add_argument("--rank", required=True, metavar="R|auto",
                     help="rank of the trajectory space (3K + 1 for K basis shapes; the paper "
                          "found 9 on its shoe), or 'auto': the rank that best predicts "
                          "hidden stretches of the reliable tracks")
    trk.add_argument("--reliable", type=int, default=30, metavar="N",
                     help="with --features auto: corners to find (default 30)")
    trk.add_argument("--edge", type=int, default=80, metavar="N",
                     help="with --features auto: edge features to find (default 80)")
    trk.add_argument("--window", type=int, default=15, metavar="PX",
                     help="Lucas-Kanade patch side, odd (default 15)")
    trk.add_argument("--refresh", type=int, default=10, metavar="FRAMES",
                     help="frames between reference-patch updates (default 10)")
    trk.add_argument("--visible", default="seen", choices=["seen", "all"],
                     help="'seen' (default): visible where the feature was seen; 'all': every "
                          "entry, the low-rank fill of unseen ones included")
    trk.add_argument("--out", type=Path, required=True, metavar="TRACKS.npz")
    trk.add_argument("--overlay", type=Path, default=None, metavar="OVERLAY.mp4",
                     help="also write the first video with the tracks drawn (reliable: hollow "
                          "blue circles, edge: filled red)")
    trk.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    trk.set_defaults(func=_track)

    mri = commands.add_parser(
        "mri", help="bone and cartilage meshes of a knee MRI",
        description="Subject-specific femur, tibia and patella with their cartilage from a "
                    "knee MRI, by registering a labelled template scan (elastic), region "
                    "growing the bones, and finding each cartilage's outer edge under a "
                    "Gaussian prior from the template. Writes DIR/labels.nii.gz (OAI codes 1-6),"
                    " a PLY and an STL per structure, thickness.csv, thickness_maps.npz, "
                    "markers.csv (gadolinium skin markers) and registration.json.")
    mri.add_argument("subject", type=Path, metavar="SUBJECT",
                     help="the subject's scan: DICOM folder, NIfTI, MetaImage (.mha/.mhd), "
                          "NRRD or a Skel Volume NPZ")
    mri.add_argument("--template-scan", type=Path, required=True, metavar="T",
                     help="the template's scan (DICOM folder, NIfTI, MetaImage, NRRD or a Skel "
                          "Volume NPZ)")
    mri.add_argument("--template-labels", type=Path, required=True, metavar="TL",
                     help="the template's labels on its grid, OAI codes 1-6")
    mri.add_argument("--markers", type=int, default=None, metavar="N",
                     help="number of gadolinium markers to expect (default: find any)")
    mri.add_argument("--mirror-template", action="store_true",
                     help="the template is the other knee (left for right): mirror it first")
    mri.add_argument("--registration", choices=("intensity", "library"), default="intensity",
                     help="intensity: Skel's least squares and demons (template and subject of "
                          "one contrast); library: SimpleITK's mutual information per bone and "
                          "demons on the template re-rendered in the subject's contrast "
                          "(docs/mri.md)")
    mri.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    mri.add_argument("--overwrite", action="store_true", help="replace an existing folder")
    mri.set_defaults(func=_mri)

    cal = commands.add_parser(
        "calibrate", help="intrinsics and poses of a fixed camera rig from a board",
        description="Calibrate a fixed rig of cameras from a checkerboard or ChArUco board "
                    "filmed by all of them: OpenCV intrinsics with distortion per camera, "
                    "then a bundle adjustment of every camera pose and board pose. The lab "
                    "frame is the first camera's, or with --origin-frame the board's in that "
                    "frame (board on the floor). Writes the Pose2Sim camera TOML "
                    "(translation in metres).")
    cal.add_argument("sources", nargs="+", type=Path, metavar="IMAGES_OR_VIDEO",
                     help="one folder of images or one video per camera, frames taken at the "
                          "same instants")
    cal.add_argument("--board", required=True, metavar="SPEC",
                     help="checkerboard:COLSxROWS:SQUARE_MM (inner corners, e.g. "
                          "checkerboard:9x6:25) or charuco:COLSxROWS:SQUARE_MM:MARKER_MM[:DICT]")
    cal.add_argument("--origin-frame", type=int, default=None, metavar="N",
                     help="the frame in which the board lies on the floor: its frame becomes "
                          "the lab frame")
    cal.add_argument("--fixed-intrinsics", action="store_true",
                     help="keep each camera's own intrinsics in the bundle adjustment")
    cal.add_argument("--out", type=Path, required=True, metavar="RIG.toml")
    cal.add_argument("--overwrite", action="store_true", help="replace an existing output")
    cal.set_defaults(func=_calibrate)

    mat = commands.add_parser(
        "match", help="correspond tracked features between the cameras of a rig",
        description="Find which track of each camera is which 3D point, from the rig's "
                    "epipolar geometry over whole trajectories; writes the tracks re-ordered "
                    "(column g is point g in every camera), with index, score_px and frames. "
                    "Unmatched tracks are left out. Give one TRACKS.npz of all cameras, or one "
                    "per camera in the rig's order (as `skel track` writes each camera's own "
                    "features).")
    mat.add_argument("tracks", type=Path, nargs="+", metavar="TRACKS.npz")
    mat.add_argument("--rig", type=Path, required=True, metavar="RIG.toml")
    mat.add_argument("--threshold", type=float, default=3.0, metavar="PX",
                     help="largest mean symmetric epipolar distance of a match (default 3; "
                          "with --frames, the first per-frame gate)")
    mat.add_argument("--frames", type=Path, nargs="+", default=None, metavar="VIDEO",
                     help=FRAMES_HELP)
    mat.add_argument("--out", type=Path, required=True, metavar="MATCHED.npz")
    mat.add_argument("--overwrite", action="store_true", help="replace an existing output")
    mat.set_defaults(func=_match)

    tri = commands.add_parser(
        "triangulate", help="3D points in the lab frame from tracks of a calibrated rig",
        description="Triangulate every tracked point in every frame from the cameras that saw "
                    "it (DLT, then reprojection refinement; undistorted first). Writes xyz "
                    "(F, P, 3) mm, reprojection_px (F, P) and n_cameras (F, P); NaN where "
                    "fewer than two cameras saw a point.")
    tri.add_argument("tracks", type=Path, nargs="+", metavar="TRACKS.npz",
                     help="one file of all cameras, or one per camera in the rig's order")
    tri.add_argument("--rig", type=Path, required=True, metavar="RIG.toml")
    tri.add_argument("--match", action="store_true",
                     help="correspond the tracks between cameras first (as skel match)")
    tri.add_argument("--threshold", type=float, default=3.0, metavar="PX",
                     help="with --match: largest mean epipolar distance of a match")
    tri.add_argument("--frames", type=Path, nargs="+", default=None, metavar="VIDEO",
                     help="with --match: " + FRAMES_HELP)
    tri.add_argument("--max-reprojection", type=float, default=3.0, metavar="PX",
                     help="leave out (NaN) entries reprojecting worse than this (default 3; "
                          "0 keeps all)")
    tri.add_argument("--basis", type=int, default=None, metavar="K",
                     help="then fit K basis shapes (homogeneous factorisation) to the points")
    tri.add_argument("--shapes", type=Path, default=None, metavar="SHAPES.npz",
                     help="with --basis: the shapes, their lab pose T_world_object and the "
                          "model's lab positions xyz")
    tri.add_argument("--out", type=Path, required=True, metavar="POINTS.npz")
    tri.add_argument("--overwrite", action="store_true", help="replace an existing output")
    tri.set_defaults(func=_triangulate)
    for sub in commands.choices.values():
        # core names its inputs as Python parameters ("reference"); say them as options here
        sub.set_defaults(options={action.dest: action.option_strings[0]
                                  for action in sub._actions if action.option_strings})
    # Every command: --quiet keeps stdout and warnings silent (errors still go to stderr);
    # --json prints one JSON object on stdout instead of the text, for scripts.
    for sub in commands.choices.values():
        if not any("--quiet" in a.option_strings for a in sub._actions):
            sub.add_argument("--quiet", action="store_true",
                             help="print nothing but errors (no summary, warnings or progress)")
        if not any("--json" in a.option_strings for a in sub._actions):
            sub.add_argument("--json", action="store_true",
                             help="print one JSON object on stdout (what was made, its figures, "
                                  "warnings, or the error) instead of the text")
    return parser


def _for_the_command_line(exc: SkelError, options: dict) -> SkelError:
    """The error with a core parameter name in ``field`` replaced by its option (--reference)."""
    option = options.get(exc.field) if exc.field else None
    if option is None or option == exc.field:
        return exc
    return SkelError(exc.reason, source=exc.source, field=option)


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    # Readers warn about recoverable oddities of a file (a header that overstates its frames);
    # the user needs the message, not the line of Skel's source that raised it.
    return f"skel: warning: {message}\n"


class _Terminated(BaseException):
    """SIGTERM, raised like KeyboardInterrupt so that every ``finally`` (the removal of a
    half-written temporary file) runs before the process ends."""


def _on_sigterm(signum, frame):
    raise _Terminated()


def _jsonable(value):
    """A report made plain for JSON: numpy scalars and arrays as numbers and lists, paths as
    text, NaN and infinities as null (strict JSON readers such as jq refuse NaN)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return _jsonable(value.tolist())
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else None
    if value is None or isinstance(value, (bool, int, str)):
        return value
    return str(value)


def _run(args, caught: list) -> int:
    """The command, its stdout silenced for --quiet and --json; warnings kept in ``caught``
    for --json (and still shown on stderr), dropped for --quiet."""
    if not (_QUIET or args.json):
        return args.func(args)
    with open(os.devnull, "w") as devnull, warnings.catch_warnings(record=True) as seen, \
            contextlib.redirect_stdout(devnull):
        warnings.simplefilter("ignore" if _QUIET else "default")
        try:
            return args.func(args)
        finally:
            caught += [str(w.message) for w in seen]
            if not _QUIET:
                for message in caught:
                    print(f"skel: warning: {message}", file=sys.stderr)


def main(argv=None) -> int:
    parser = build_parser()
    # `skel batch FOLDER --segment ...` hands the options it does not know to skel correct.
    args, extra = parser.parse_known_args(argv)
    if extra and not getattr(args, "passes_options", False):
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    args.extra = extra
    if not args.debug:
        warnings.formatwarning = _one_line_warning
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_sigterm)
    global _QUIET
    _QUIET = bool(getattr(args, "quiet", False))
    args.json = bool(getattr(args, "json", False))
    args.report, caught, error = {}, [], None
    try:
        code = _run(args, caught)
    except _Terminated:
        print("skel: terminated", file=sys.stderr)
        code = 128 + signal.SIGTERM
    except BrokenPipeError:
        # The reader of our output went away (`skel info f | head`): not an error of ours.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except SkelError as exc:
        if args.debug:
            raise
        error = _for_the_command_line(exc, getattr(args, "options", {}))
        print(f"skel: error: {error}", file=sys.stderr)
        code = 2
    except KeyboardInterrupt:
        print("skel: interrupted", file=sys.stderr)
        code = 130
    if args.json:
        record = {"command": args.command, "ok": code == 0, "exit_code": code,
                  "warnings": caught, **args.report}
        if error is not None:
            record.update(error=str(error), reason=error.reason, source=error.source,
                          field=error.field)
        print(json.dumps(_jsonable(record), indent=2, allow_nan=False))
    return code


if __name__ == "__main__":
    sys.exit(main())
