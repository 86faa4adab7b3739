"""The study's markerless sections (paper section 3, Tables 2 and 4, Figure 4): non-rigid 3D
shapes from image tracks of Skel's synthetic shoe, torso and face, from one or two uncalibrated
cameras, from a calibrated rig, and end to end from rendered video; and the standard NRSfM
sequences of ../shared/data beside the published results of Dai, Li & He (CVPR 2012).

Errors (shared with bench/bench_nrsfm.py, bench/bench_cameras.py and bench/bench_track.py):

* `percent_of_size`: the estimate brought onto the truth (`skel.pipeline.shapes.align_to`: one
  orthogonal alignment for the whole sequence, reflection allowed, and the least-squares
  scale, both shapes centred per frame; then the least-squares scale of each frame, which a
  scaled orthographic camera cannot observe), the RMS over every point of every frame of the
  3D distance, divided by the object's size (`object_size_mm`: the largest distance between
  two points of the truth's mean shape), in %.
* `scaled_shape_error`: Akhter's normalised error (`skel.nrsfm.metrics.shape_error`) after
  bringing the estimate to the truth's units by the ratio of the first camera's scales (how the
  benches have always scored the synthetic scenes).
* `tracking_rms_px`: RMS image distance (px) between tracked and true positions over a mask.
* Table 4 (`table4_scores`): RMS 3D distance (mm) in the lab frame, no alignment (the rig is
  calibrated, so the reconstruction has absolute position, orientation and scale).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from . import figure_path, plain, pyplot, save_figure, section

#: The paper's Table 2 (face, two uncalibrated cameras, RMS 3D error, % of face size).
PAPER_TABLE2_PCT = {"rigid": 3.18, 1: 3.28, 2: 2.95, 3: 2.65, 4: 2.46, 5: 2.26}
#: The paper's Table 4 (real shoe video, calibrated cameras, RMS 3D error, mm).
PAPER_TABLE4_MM = {"rigid": 2.3, 1: 2.6, 2: 2.3, 3: 2.0, 4: 1.8, 5: 1.7}
#: The report's names of the Table 4 rows that are not a K.
TABLE4_NAMES = {"rigid (S&V)": "rigid (Spoor & Veldpaus)",
                "triangulated": "triangulated points (no model)"}
#: The standard sequences: (published K, Akhter's error of Dai, Li & He 2012), from the comment
#: in their released code (../shared/data/README.md).
DAI_2012 = {"drink": (12, 0.0266), "pickup": (12, 0.1731), "yoga": (10, 0.1150),
            "stretch": (11, 0.1034)}
KS = (1, 2, 3, 4, 5)
#: Pixel noise (standard deviation per coordinate) on the synthetic scenes' tracks.
NOISE_PX = 0.5
#: Table 4's rig tracks: missing entries at random besides self-occlusion.
TABLE4_MISSING = 0.05


def default_data_root() -> Path:
    """``SKEL_DATA`` if set, else ``../shared/data`` beside the repository's root."""
    return Path(os.environ.get("SKEL_DATA", Path(__file__).resolve().parents[3].parent
                               / "shared" / "data"))


def _fmt(x, digits: int = 2) -> str:
    """A number for the text: fixed digits, "n/a" for None or NaN."""
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def _tick(progress, done, total):
    if progress is not None:
        progress(done, total)


# -- scores ---------------------------------------------------------------------------------------

def object_size_mm(points: np.ndarray) -> float:
    """The size of an object, mm: the largest distance between two points of its mean shape
    (points (F, P, 3), each frame centred first)."""
    from scipy.spatial.distance import pdist

    centred = points - points.mean(axis=1, keepdims=True)
    return float(pdist(centred.mean(axis=0)).max())


def rms_error_mm(estimate, truth) -> float:
    """RMS 3D distance (truth's units, mm) per point per frame of ``estimate`` (`Shapes`) after
    `skel.pipeline.shapes.align_to` onto ``truth`` (`Shapes`: one orthogonal alignment and
    scale for the sequence), then the least-squares scale of each frame.

    Why per frame: a scaled orthographic camera sees ``s_f R_f X_f``, so the size of each
    frame's shape trades freely against that frame's camera scale (the factorisations put
    the depth changes of the weak perspective into the shape's coefficients); only the shape
    is observable, not its size in each frame."""
    from skel.pipeline.shapes import align_to

    aligned = align_to(estimate, truth).points
    centred = truth.points - truth.points.mean(axis=1, keepdims=True)
    scale = np.sum(aligned * centred, axis=(1, 2)) / np.maximum(
        np.sum(aligned * aligned, axis=(1, 2)), 1e-300)
    aligned = aligned * scale[:, None, None]
    return float(np.sqrt(np.mean(np.sum((aligned - centred) ** 2, axis=-1))))


def percent_of_size(estimate, truth) -> float:
    """`rms_error_mm` as % of `object_size_mm` of the truth (the paper's Table 2 unit)."""
    return 100.0 * rms_error_mm(estimate, truth) / object_size_mm(truth.points)


def scaled_shape_error(result, true_rotations, true_points, *, per_frame: bool = False):
    """Akhter's error (`skel.nrsfm.metrics.shape_error`) of a `Reconstruction` against the true
    points (F, P, 3), the estimate first brought to the truth's units by the ratio of the first
    camera's scales (mean row norm of ``rotations[0]``, pixels per unit)."""
    from skel.nrsfm.metrics import shape_error

    true_scale = np.linalg.norm(true_rotations[0], axis=-1).mean()
    own = np.linalg.norm(result.rotations[0], axis=-1).mean()
    return shape_error(result.points * own / true_scale, true_points, per_frame=per_frame)


def tracking_rms_px(estimate, truth, mask) -> float:
    """RMS image distance (px) between ``estimate`` and ``truth`` (..., 2) where ``mask``."""
    error = np.linalg.norm(estimate - truth, axis=-1)[mask]
    return float(np.sqrt(np.mean(error ** 2))) if error.size else float("nan")


def load_sequence(name: str, data_root=None):
    """A standard NRSfM sequence: ``(uv (1, F, P, 2), true points (F, P, 3))``."""
    from scipy.io import loadmat

    from skel.nrsfm.metrics import stacked_to_points

    root = default_data_root() if data_root is None else Path(data_root)
    data = loadmat(root / "nrsfm" / f"{name}.mat")
    W = data["W"]
    return np.stack([W[0::2], W[1::2]], axis=-1)[None], stacked_to_points(data["S"])


def video_3d_error(uv, scene, k: int, *, per_frame: bool = False):
    """`scaled_shape_error` of BMM (`skel.pipeline.nrsfm.reconstruct`, K = ``k``) on every entry
    of ``uv`` (C, F, P, 2) of a `skel.synth.video.VideoScene`; raises if the fit fails."""
    from skel.types import Tracks
    from skel.pipeline.nrsfm import reconstruct

    result, _ = reconstruct(Tracks(uv, np.ones(uv.shape[:3], bool)), basis=k)
    return scaled_shape_error(result, scene.scene.rotations, scene.points, per_frame=per_frame)


def table4_scores(cameras, *, frames: int, points: int, seed: int = 0,
                  noise_px: float = NOISE_PX, missing: float = TABLE4_MISSING, progress=None):
    """Table 4 on projected tracks: the synthetic shoe in ``cameras`` (`skel.synth.cameras.
    shoe_tracks`: true projections + noise, self-occlusion, random losses, shuffled track
    order) -> automatic matching -> triangulation -> homogeneous factorisation with K = 1..5
    (`skel.pipeline.cameras.calibrated_pipeline`), and a Spoor & Veldpaus rigid fit of the
    triangulated points (`rigid_reconstruction`).

    Returns ``(rows, quality)``: one dict per model with ``skel_mm`` (RMS 3D distance, mm, in
    the lab frame, over every matched point of every frame, the occluded ones filled by the
    model), ``skel_seen_mm`` (the same over the triangulated entries), ``paper_mm``,
    ``fit_rms_mm``, ``n_fev``, ``converged``, ``seconds``; and ``quality`` = (precision,
    recall) of the matching (`skel.cameras.match.match_quality`, pairs co-visible >= 10
    frames).
    """
    from skel.cameras.match import match_quality
    from skel.synth.cameras import shoe_tracks

    rt = shoe_tracks(cameras, frames=frames, points=points, seed=seed, noise_px=noise_px,
                     missing=missing)

    def truth_of(m):
        first = np.argmax(m.index >= 0, axis=0)
        return rt.xyz[:, rt.order[first, m.index[first, np.arange(m.index.shape[1])]]]

    rows, m = table4_models(cameras, rt.uv, rt.visible, truth_of, progress=progress)
    return rows, match_quality(m.index, rt.order, rt.visible, min_frames=10)


def table4_models(cameras, uv, visible, truth_of, *, images=None, progress=None):
    """The models of Table 4 on a rig's tracks (each camera's in its own order): automatic
    matching (once), then per K the triangulation and homogeneous factorisation of the matched
    points (`skel.pipeline.cameras.calibrated_pipeline`), a Spoor & Veldpaus rigid fit of the
    triangulated points (`rigid_reconstruction`) and the triangulated points themselves.

    ``truth_of(matching)`` gives the true lab positions (F, G, 3) of the matched points;
    ``images[c][f]`` (grey), when given, add appearance to the matching, which then also
    drops the frames where a matched track disagrees with the others. Returns
    ``(rows, matching)``; the rows as `table4_scores` describes them.
    """
    from skel.cameras.match import match_tracks, reorder
    from skel.pipeline.cameras import calibrated_pipeline, rigid_reconstruction

    m = match_tracks(cameras, uv, visible, images=images)
    uv_m, vis_m = reorder(uv, visible, m.index, m.agree)     # agree: None without images
    truth = truth_of(m)
    rows = []
    for i, k in enumerate(KS):
        start = time.perf_counter()
        res = calibrated_pipeline(cameras, uv_m, vis_m, k=k, matched=True)
        e = np.linalg.norm(res.shapes.points - truth, axis=-1)
        tri_xyz = res.triangulation.xyz
        seen = np.isfinite(tri_xyz[..., 0])
        rows.append({"model": f"K = {k}", "skel_mm": float(np.sqrt(np.nanmean(e ** 2))),
                     "skel_seen_mm": float(np.sqrt(np.nanmean(e[seen] ** 2))),
                     "paper_mm": PAPER_TABLE4_MM[k], "fit_rms_mm": res.shapes.rms_mm,
                     "n_fev": res.shapes.n_fev, "converged": bool(res.shapes.success),
                     "seconds": time.perf_counter() - start})
        _tick(progress, i + 1, len(KS))
    rigid = np.linalg.norm(rigid_reconstruction(tri_xyz) - truth, axis=-1)
    rows.insert(0, {"model": "rigid (S&V)", "skel_mm": float(np.sqrt(np.nanmean(rigid ** 2))),
                    "skel_seen_mm": float(np.sqrt(np.nanmean(rigid[seen] ** 2))),
                    "paper_mm": PAPER_TABLE4_MM["rigid"], "fit_rms_mm": float("nan"),
                    "n_fev": 0, "converged": True, "seconds": 0.0})
    tri = np.linalg.norm(tri_xyz - truth, axis=-1)
    rows.append({"model": "triangulated", "skel_mm": float(np.sqrt(np.nanmean(tri ** 2))),
                 "skel_seen_mm": float(np.sqrt(np.nanmean(tri ** 2))),
                 "paper_mm": float("nan"), "fit_rms_mm": float("nan"), "n_fev": 0,
                 "converged": True, "seconds": 0.0})
    return rows, m


def _fit(method: str):
    """The full fit of a method (`skel.pipeline.nrsfm.fitter`, with Bregler's joint polish)."""
    from skel.pipeline.nrsfm import fitter

    return fitter(method)


def _rigid_factorisation(uv, visible):
    """Tomasi & Kanade's rigid factorisation (one rigid shape, K = 1) from the rigid start of
    `skel.nrsfm.bregler`, refined with the rig held constant."""
    from skel.nrsfm.bregler import bregler

    return bregler(uv, visible, k=1, init="rigid")


# -- Table 2 --------------------------------------------------------------------------------------

def _against_paper(path, skel, label, lines, paper, *, ylabel: str, title: str) -> None:
    """Error against K: Skel's curve (blue) with its reference ``lines`` ((value, colour,
    style, label) horizontals), the paper's curve and its rigid value in grey."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(KS, skel, "o-", color="tab:blue", label=label)
    for value, colour, style, name in lines:
        ax.axhline(value, color=colour, ls=style, label=name)
    ax.plot(KS, [paper[k] for k in KS], "s-", color="grey", label="paper")
    ax.axhline(paper["rigid"], color="grey", ls="--", label="paper rigid (S&V)")
    ax.set_xlabel("number of basis shapes K")
    ax.set_ylabel(ylabel)
    ax.set_xticks(KS)
    ax.legend(fontsize=8)
    ax.set_title(title)
    save_figure(fig, path)


def table2(out, *, frames: int = 300, progress=None) -> dict:
    """Table 2: the synthetic face seen by two uncalibrated cameras (0.5 px noise), BMM with
    K = 1..5 and a rigid factorisation, RMS 3D error as % of face size beside the paper's."""
    from skel.synth.nrsfm import scene
    from skel.synth.samples import SAMPLE_NRSFM

    method = SAMPLE_NRSFM["face"]
    sc = scene("face", cameras=2, noise_px=NOISE_PX, frames=frames, seed=0)
    truth = sc.shapes
    size_mm = object_size_mm(truth.points)
    total = len(KS) + 1
    rigid = _rigid_factorisation(sc.uv, sc.visible)
    rigid_pct = percent_of_size(rigid.shapes, truth)
    _tick(progress, 1, total)
    errors = {}
    for i, k in enumerate(KS):
        errors[k] = percent_of_size(_fit(method)(sc.uv, sc.visible, k).shapes, truth)
        _tick(progress, i + 2, total)

    rows = [["rigid (Tomasi-Kanade rigid factorisation)", plain(rigid_pct),
             PAPER_TABLE2_PCT["rigid"]]]
    rows += [[f"K = {k} ({method})", plain(errors[k]), PAPER_TABLE2_PCT[k]] for k in KS]
    path, rel = figure_path(out, "table2")
    _against_paper(path, [errors[k] for k in KS], f"Skel ({method})", [
        (rigid_pct, "tab:blue", "--", "Skel rigid")], PAPER_TABLE2_PCT,
        ylabel="RMS 3D error (% of face size)", title="Table 2: face, two uncalibrated cameras")

    best = min(KS, key=lambda k: errors[k])
    true_k = sc.k
    falls = all(errors[a] >= errors[b] - 1e-9 for a, b in zip(KS[:true_k - 1], KS[1:true_k]))
    text = (
        f"Skel's synthetic face (`skel.synth.nrsfm`, {sc.points.shape[1]} points, {frames} "
        f"frames, true K = {true_k}, face size {size_mm:.0f} mm) seen by two uncalibrated "
        f"scaled-orthographic cameras on a fixed rig, with {NOISE_PX} px Gaussian noise per "
        f"coordinate, reconstructed by the multi-camera factorisation ({method}, "
        "`skel.nrsfm`) with K = 1..5 basis shapes. *Rigid* is the rigid factorisation of "
        "Tomasi & Kanade (one rigid shape for all frames, `skel.nrsfm.bregler` with K = 1 from "
        "its rigid start, then refined): a Spoor & Veldpaus fit needs 3D markers in every "
        "frame, which uncalibrated cameras do not give, so this is its analogue here; it is "
        "the same model as K = 1, fitted by another algorithm. Error: each estimate aligned "
        "onto the true 3D points (one orthogonal alignment for the sequence, both centred per "
        "frame, and the least-squares scale of each frame, which a scaled orthographic "
        "camera cannot tell from the shape's size), the RMS over every point and frame of "
        "the 3D distance, as % of the face size (the largest distance between two points of "
        "the true mean shape). The paper's numbers are from a real face video, so only the "
        f"trend compares. Skel's error is lowest at K = {best} ({errors[best]:.2f} %, paper "
        f"{PAPER_TABLE2_PCT[5]:.2f} % at K = 5) against {rigid_pct:.2f} % rigid; "
        + ("it falls with every added mode up to the true K"
           if falls else "it does not fall with every added mode up to the true K (Skel "
                         "misses the paper's trend there)")
        + (f"; beyond it, K = {max(KS)} gives {errors[max(KS)]:.2f} % against "
           f"{errors[true_k]:.2f} % at the true K = {true_k} (the scene has no more modes)."
           if true_k < max(KS) else ".")
        + " Skel's errors are well below the paper's because these tracks are exact "
          "projections with 0.5 px noise, where the paper's came from tracking a real video.")
    table = {"caption": "Table 2 recomputed: RMS 3D reconstruction error per point per frame, "
                        "% of face size (synthetic face, two uncalibrated cameras, 0.5 px "
                        "noise; one orthogonal alignment, a scale per frame), beside the "
                        "paper's (real face video, % of face size)",
             "header": ["method", "Skel error (% of face size)", "paper (% of face size)"],
             "rows": rows}
    return section("table2", "Table 2: face from two uncalibrated cameras", text,
                   tables=[table], figures=[{"path": rel, "caption": "RMS 3D error (% of face "
                                             "size) against K: Skel (blue), rigid dashed; the "
                                             "paper's Table 2 in grey"}])


# -- error against K ------------------------------------------------------------------------------

def k_curves(out, *, frames: int = 60, data_root=None, progress=None, scenes=None) -> dict:
    """Error against K for the synthetic shoe, torso and face (or ``scenes``) with one and two
    cameras (the method of `skel.synth.samples.SAMPLE_NRSFM` per scene), and BMM on the standard
    sequences of ``data_root``/nrsfm at the published K beside Dai et al. 2012."""
    from skel.nrsfm.metrics import shape_error
    from skel.synth.nrsfm import K_TRUE, SCENES, scene
    from skel.synth.samples import SAMPLE_NRSFM

    SCENES = tuple(SCENES if scenes is None else scenes)
    root = default_data_root() if data_root is None else Path(data_root)
    have_sequences = all((root / "nrsfm" / f"{n}.mat").is_file() for n in DAI_2012)
    total = len(SCENES) * 2 * len(KS) + (len(DAI_2012) if have_sequences else 0)
    done = 0
    curves = {}            # (scene, cameras) -> [error % per K]
    sizes = {}
    for name in SCENES:
        fit = _fit(SAMPLE_NRSFM[name])
        for cameras in (1, 2):
            sc = scene(name, cameras=cameras, noise_px=NOISE_PX, frames=frames, seed=0)
            sizes[name] = object_size_mm(sc.points)
            curve = []
            for k in KS:
                curve.append(percent_of_size(fit(sc.uv, sc.visible, k).shapes, sc.shapes))
                done += 1
                _tick(progress, done, total)
            curves[name, cameras] = curve

    path, rel = figure_path(out, "k_curves")
    plt = pyplot()
    fig, axes = plt.subplots(1, len(SCENES), figsize=(4 * len(SCENES), 3.8), squeeze=False)
    for ax, name in zip(axes[0], SCENES):
        for cameras, style in ((1, "o-"), (2, "s--")):
            ax.plot(KS, curves[name, cameras], style,
                    label=f"{cameras} camera{'s' if cameras > 1 else ''}")
        ax.axvline(K_TRUE[name], color="grey", lw=0.8, ls=":")
        ax.set_title(f"{name} ({SAMPLE_NRSFM[name]}, true K = {K_TRUE[name]})")
        ax.set_xlabel("K")
        ax.set_xticks(KS)
        ax.set_ylabel("RMS 3D error (% of size)")
        ax.legend()
    fig.tight_layout()
    save_figure(fig, path)

    scene_table = {
        "caption": f"RMS 3D error per point per frame, % of object size, against K (synthetic "
                   f"scenes, {frames} frames, {NOISE_PX} px noise; one orthogonal alignment, a "
                   "scale per frame)",
        "header": ["scene", "cameras", "method", "true K", "size (mm)"]
                  + [f"K = {k} (%)" for k in KS],
        "rows": [[name, cameras, SAMPLE_NRSFM[name], K_TRUE[name], plain(sizes[name])]
                 + [plain(e) for e in curves[name, cameras]]
                 for name in SCENES for cameras in (1, 2)]}
    misses = [f"{n} with {c} camera{'s' if c > 1 else ''} ({SAMPLE_NRSFM[n]}: "
              f"{_fmt(curves[n, c][K_TRUE[n] - 1])} % at the true K against "
              f"{_fmt(curves[n, c][0])} % rigid)"
              for n in SCENES for c in (1, 2) if not curves[n, c][K_TRUE[n] - 1] < curves[n, c][0]]
    text = (f"Each synthetic scene (`skel.synth.nrsfm`, {frames} frames, {NOISE_PX} px noise) "
            "from one camera and from two uncalibrated cameras on a fixed rig, reconstructed "
            "with K = 1..5 by the method Skel's sample reconstructions use for it "
            "(`SAMPLE_NRSFM`: Bregler's factorisation with its joint refinement for the shoe "
            "and torso, BMM for the face); error as in Table 2 (RMS after orthogonal "
            "alignment and a scale per frame, % of the largest distance between two points "
            "of the true mean shape). "
            + ("The true K gives a lower error than the rigid K = 1 in every case."
               if not misses else
               f"The true K gives a lower error than the rigid K = 1 in "
               f"{2 * len(SCENES) - len(misses)} of {2 * len(SCENES)} cases; Skel fails on "
               + "; ".join(misses) + ": the fit reprojects to the noise level but its 3D "
               "shape is wrong, so more basis shapes make the error worse there."))
    tables = [scene_table]
    if have_sequences:
        rows = []
        for name, (k, dai) in DAI_2012.items():
            uv, truth = load_sequence(name, root)
            result = _fit("bmm")(uv, None, k)
            error = shape_error(result.points, truth)
            rows.append([name, uv.shape[1], k, plain(error), dai,
                         plain(100 * (error / dai - 1))])
            done += 1
            _tick(progress, done, total)
        worse = [r[0] for r in rows if r[3] is not None and r[3] > r[4]]
        tables.append({
            "caption": "The standard NRSfM sequences (Akhter et al., CMU motion capture; "
                       "orthographic, noise-free): Akhter's normalised 3D error (mean over "
                       "frames of the mean point distance, shapes divided by the truth's mean "
                       "row standard deviation, one orthogonal alignment), BMM at the "
                       "published K, beside Dai, Li & He 2012 as published in their code",
            "header": ["sequence", "frames", "K", "Skel BMM error", "Dai et al. 2012 error",
                       "Skel vs Dai (%)"],
            "rows": rows})
        text += (" On the four standard sequences BMM (Skel's implementation of the "
                 "prior-free block-matrix method) is scored with Akhter's error at the "
                 "published K; " + (f"it is worse than the published numbers on "
                                    f"{', '.join(worse)}." if worse else
                                    "it matches or beats the published numbers on all four."))
    else:
        text += (f" The standard sequences were not run: `{root / 'nrsfm'}` with "
                 f"{', '.join(n + '.mat' for n in DAI_2012)} was not found (set SKEL_DATA).")
    return section("k_curves", "Error against the number of basis shapes", text,
                   tables=tables, figures=[{"path": rel, "caption": "RMS 3D error (% of "
                                            "object size) against K, one camera (solid) and "
                                            "two (dashed); dotted: the true K"}])


# -- Table 4 --------------------------------------------------------------------------------------

def table4(out, *, points: int = 30, frames: int = 60, progress=None) -> dict:
    """Table 4: the synthetic shoe in a calibrated 4-camera rig, homogeneous factorisation with
    K = 1..5 and a Spoor & Veldpaus rigid fit, RMS 3D error (mm) beside the paper's."""
    from skel.synth.cameras import rig

    cameras = rig(4, seed=0)
    rows, (precision, recall) = table4_scores(cameras, frames=frames, points=points,
                                              progress=progress)
    table_rows = [[TABLE4_NAMES.get(r["model"], r["model"]), plain(r["skel_seen_mm"]),
                   plain(r["skel_mm"]), plain(r["paper_mm"]),
                   ("yes" if r["converged"] else "no") if r["model"].startswith("K")
                   else "n/a (no refinement)"] for r in rows]
    errors = {r["model"]: r["skel_mm"] for r in rows}
    seen_mm = {r["model"]: r["skel_seen_mm"] for r in rows}
    ks = [seen_mm[f"K = {k}"] for k in KS]
    path, rel = figure_path(out, "table4")
    _against_paper(path, ks, "Skel (triangulated entries)", [
        (seen_mm["rigid (S&V)"], "tab:blue", "--", "Skel rigid (S&V)"),
        (seen_mm["triangulated"], "tab:green", ":", "triangulated")], PAPER_TABLE4_MM,
        ylabel="RMS 3D error (mm)", title="Table 4: shoe, calibrated cameras")

    best = min(KS, key=lambda k: seen_mm[f"K = {k}"])
    unconverged = [k for k, r in zip(KS, rows[1:]) if not r["converged"]]
    bad_fill = [k for k in KS if errors[f"K = {k}"] > 2 * seen_mm[f"K = {k}"]]
    falls = all(seen_mm[f"K = {a}"] > seen_mm[f"K = {a + 1}"] for a in KS[:-1])
    text = (
        f"The synthetic shoe (K = 3, {points} points, {frames} frames) in Skel's 4-camera "
        "rig (`skel.synth.cameras.rig`, with lens distortion; the generator's calibration is "
        "used, not one estimated from board images). The tracks are the true projections "
        f"with {NOISE_PX} px Gaussian noise, self-occlusion and {TABLE4_MISSING:.0%} of the "
        "entries lost at random, in a shuffled order per camera: projected ground truth, not "
        "tracks of a video. Correspondence between the cameras was found automatically "
        f"(`skel.cameras.match`, geometry only: precision {precision:.3f}, recall "
        f"{recall:.3f} over the pairs co-visible in at least 10 frames); the matched points "
        "are triangulated and factorised with K homogeneous basis shapes "
        "(`skel.pipeline.cameras.calibrated_pipeline`); *rigid* is a Spoor & Veldpaus fit of "
        "the triangulated shape of the frame with most points to every frame. Error: RMS over "
        "points and frames of the 3D distance (mm) to the true lab position, no alignment "
        "(the rig fixes position, orientation and scale): over the entries that were "
        "triangulated (seen by two cameras), and over every matched point of every frame, "
        "the unseen ones filled by the model. The paper's numbers are from its real shoe "
        "video. Where triangulated, Skel's error is lowest at "
        f"K = {best} ({seen_mm[f'K = {best}']:.2f} mm) against {seen_mm['rigid (S&V)']:.2f} mm "
        "rigid and " + ("falls with every added basis shape, as in the paper. " if falls else
                        "does not keep falling with K as the paper's does (1.7 mm at K = 5); "
                        "Skel misses that trend. ")
        + (f"The homogeneous refinement stopped unconverged (at its evaluation cap) for "
           f"K = {', '.join(map(str, unconverged))}. " if unconverged else "")
        + (f"Over every matched point the model's fill of the entries no two cameras saw "
           f"dominates for K = {', '.join(map(str, bad_fill))} ("
           + ", ".join(f"{errors[f'K = {k}']:.1f}" for k in bad_fill)
           + " mm): it extrapolates badly where a point is rarely seen." if bad_fill else
           "The model's fill of the entries no two cameras saw stays within twice the "
           "error where triangulated for every K."))
    table = {"caption": "Table 4 recomputed: RMS 3D reconstruction error per point per frame "
                        "(mm) in the lab frame of a calibrated 4-camera rig (synthetic shoe, "
                        "projected tracks + 0.5 px noise, matched automatically), beside the "
                        "paper's (real shoe video, mm)",
             "header": ["model", "Skel RMS, triangulated entries (mm)",
                        "Skel RMS, every matched point (mm)", "paper (mm)",
                        "refinement converged"],
             "rows": table_rows}
    return section("table4", "Table 4: shoe from calibrated cameras", text, tables=[table],
                   figures=[{"path": rel, "caption": "RMS 3D error (mm, over the triangulated "
                             "entries) against K: Skel (blue), rigid dashed, the triangulated "
                             "points themselves dotted; the paper's Table 4 in grey"}])


# -- video -> shapes ------------------------------------------------------------------------------

def _overlay_figure(frame, uv, visible, kind, path, title):
    """One frame with its tracks drawn as `skel.pipeline.track.write_overlay` draws them (the
    paper's Figure 4): reliable features hollow blue circles, edge features filled red ones,
    unseen entries left out."""
    plt = pyplot()
    height, width = frame.shape
    fig, ax = plt.subplots(figsize=(width / 100, height / 100))
    ax.imshow(frame, cmap="gray", vmin=0, vmax=255)
    reliable = (kind == "reliable") & visible
    edge = (kind != "reliable") & visible
    ax.scatter(uv[reliable, 0], uv[reliable, 1], s=60, facecolors="none", edgecolors="blue",
               linewidths=1.2, label="reliable (2D texture)")
    ax.scatter(uv[edge, 0], uv[edge, 1], s=14, color="red", label="edge (1D texture)")
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.set_axis_off()
    ax.set_title(title, fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def video_to_shapes(out, *, frames: int = 200, progress=None) -> dict:
    """The markerless chain end to end on the rendered shoe video: render -> track (affine LK
    + rank-constrained flow, `skel.pipeline.track`) -> BMM (`skel.pipeline.nrsfm`) -> 3D error
    against the scene's truth; plain pyramidal Lucas-Kanade as the baseline."""
    from skel.synth.nrsfm import K_TRUE
    from skel.synth.video import video
    from skel.track.lk import pyramidal_lk
    from skel.pipeline.track import track, write_overlay

    total = 5
    sc = video("shoe", frames=frames, cameras=1, seed=0)
    _tick(progress, 1, total)
    plain_lk = np.stack([pyramidal_lk(v, sc.uv[c, 0])[0] for c, v in enumerate(sc.frames)])
    _tick(progress, 2, total)
    result = track(list(sc.frames), list(sc.uv[:, 0]), rank=None, kind=sc.kind, fps=sc.fps)
    _tick(progress, 3, total)
    reliable, seen = sc.reliable, sc.visible
    both = seen & result.visible

    def px(estimate, kinds, mask):
        return plain(tracking_rms_px(estimate[:, :, kinds], sc.uv[:, :, kinds],
                                       mask[:, :, kinds]))

    track_rows = [
        ["plain pyramidal LK (frame to frame)", px(plain_lk, reliable, seen),
         px(plain_lk, ~reliable, seen)],
        [f"Skel: affine LK + rank-constrained flow (r = {result.rank}, auto)",
         px(result.uv, reliable, seen), px(result.uv, ~reliable, seen)],
        ["Skel, only entries it reports seen", px(result.uv, reliable, both),
         px(result.uv, ~reliable, both)]]

    k = K_TRUE["shoe"]
    errors, per_frame = {}, {}
    for label, uv in (("Skel tracks", result.uv), ("true 2D positions", sc.uv),
                      ("plain LK tracks", plain_lk)):
        try:
            errors[label], per_frame[label] = video_3d_error(uv, sc, k, per_frame=True)
        except (np.linalg.LinAlgError, ValueError):
            errors[label], per_frame[label] = float("nan"), None
    _tick(progress, 4, total)
    recon_rows = [[label, plain(e)] for label, e in errors.items()]

    middle = frames // 2
    overlay, overlay_rel = figure_path(out, "video_overlay")
    _overlay_figure(sc.frames[0, middle], result.uv[0, middle], result.visible[0, middle],
                    result.kind, overlay, f"shoe, frame {middle} of {frames}: Skel's tracks")
    mp4 = Path(out) / "report" / "video_overlay.mp4"
    outputs = []
    try:
        write_overlay(mp4, list(sc.frames), result, overwrite=True)
        outputs.append("report/video_overlay.mp4")
    except ValueError:        # no MP4 writer on this machine: the PNG frame still shows it
        pass
    curve, curve_rel = figure_path(out, "video_error")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for label, values in per_frame.items():
        if values is not None:
            ax.plot(values, label=f"from {label}")
    ax.set_xlabel("frame")
    ax.set_ylabel("Akhter's normalised 3D error")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, curve)
    _tick(progress, 5, total)

    skel_rel, skel_edge = track_rows[1][1], track_rows[1][2]
    plain_edge = track_rows[0][2]
    text = (
        f"The shoe rendered as a 640 x 480 grey video (`skel.synth.video`, {frames} frames, "
        "one camera, large rotations, lighting change, 1 grey level of noise) with "
        f"{int(reliable.sum())} reliable (2D texture) and {int((~reliable).sum())} edge (1D "
        "texture) features given in the first frame with their kinds. Skel's tracker "
        "(`skel.pipeline.track`: affine Lucas-Kanade for the reliable features, then the "
        "rank-constrained flow for all, rank chosen by held-out prediction) against plain "
        "pyramidal Lucas-Kanade; tracking error: RMS image distance (px) to the true "
        "positions over the entries where the feature truly faces the camera (last row: "
        "only where Skel also reports it seen; the others include its low-rank fill). "
        f"Skel: {_fmt(skel_rel)} px reliable, {_fmt(skel_edge)} px edge; plain LK "
        f"{_fmt(plain_edge)} px on the edge features. The tracks then go to BMM "
        f"(`skel.pipeline.nrsfm.reconstruct`) with the true K = {k}, every entry used (the "
        "tracker's low-rank fill where it lost a feature; for the true 2D positions, the true "
        "projection of hidden points), scored with Akhter's normalised 3D error after "
        "bringing the estimate to the truth's units by the ratio of the camera scales: "
        f"{_fmt(errors['Skel tracks'], 3)} from Skel's tracks, "
        f"{_fmt(errors['true 2D positions'], 3)} from the true 2D positions, "
        f"{_fmt(errors['plain LK tracks'], 3)} from plain LK. "
        + ("Even the true 2D positions give a large error: on this single-camera shoe the "
           "3D error measures the factorisation (BMM), not the tracker. "
           if errors["true 2D positions"] > 0.2 else "")
        + "The scene covers the same motion whatever the number of frames, so a shorter "
          "video has larger steps between frames and tracks worse; the paper's video had 500 "
          "frames. The paper shows this chain only as figures (4 and 5), so there is no "
          "number to compare.")
    return section(
        "video", "Video to 3D shapes: the shoe, tracked and reconstructed", text,
        tables=[{"caption": "Tracking error, RMS image distance (px) to the true positions "
                            "over truly visible entries",
                 "header": ["tracker", "reliable features (px)", "edge features (px)"],
                 "rows": track_rows},
                {"caption": f"3D reconstruction (BMM, K = {k}) from each set of tracks: "
                            "Akhter's normalised 3D error (mean point distance over the "
                            "truth's mean coordinate spread, unitless)",
                 "header": ["tracks", "Akhter's error"], "rows": recon_rows}],
        figures=[{"path": overlay_rel, "caption": f"Frame {middle}: reliable features hollow "
                  "blue, edge features filled red (as the paper's Figure 4)"},
                 {"path": curve_rel, "caption": "Akhter's 3D error per frame"}],
        outputs=outputs)


__all__ = ["table2", "k_curves", "table4", "video_to_shapes", "percent_of_size",
           "rms_error_mm", "object_size_mm", "scaled_shape_error", "tracking_rms_px",
           "load_sequence", "video_3d_error", "table4_scores", "DAI_2012", "PAPER_TABLE2_PCT",
           "PAPER_TABLE4_MM", "default_data_root"]
