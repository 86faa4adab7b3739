"""The study's MRI sections: the protocol phantom segmented by the demo (through the Blender
add-on's *Segment Knee MRI*), scored against the phantom's own labels, and the real DESS knee
of ../shared/data segmented with a template made from a manual OAI label map, beside the
cartilage that another tool (pyKNEEr) reported for it.

Scores (shared with bench/bench_mri.py): Dice per structure; mean symmetric surface distance
per bone (mm, vertex to nearest vertex between the estimated and the true meshes); cartilage
mean thickness (mm, along the bone normals, the same measure on the estimate and on the true
labels).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from skel.errors import SkelError
from skel.types import Mesh, Volume
from . import figure_path, pyplot, save_figure, section

#: What pyKNEEr reported for the real DESS knee's femoral cartilage (../shared/data README).
PYKNEER = {"volume_mm3": 8716.0, "mean_mm": 1.93}
#: The OAI knee whose manual labels make the real knee's template, and the DESS contrast's seed.
DESS_TEMPLATE = ("9014797_00m", 5)


def oai_labels(data_root, name: str) -> Volume:
    """An OAI label map, lesion codes (7-9, inside bones) given to the nearest structure."""
    from skel.io import read_volume
    from skel.pipeline.mri import structure_codes

    return structure_codes(read_volume(Path(data_root) / "knee_labels_oai"
                                       / f"{name}_labels.nii.gz"))


def dice(a: np.ndarray, b: np.ndarray) -> float:
    total = np.count_nonzero(a) + np.count_nonzero(b)
    return 2.0 * np.count_nonzero(a & b) / total if total else float("nan")


def surface_distance(a: Mesh, b: Mesh) -> float:
    """Mean symmetric vertex-to-nearest-vertex distance between two meshes, mm."""
    from scipy.spatial import cKDTree

    ab, _ = cKDTree(b.vertices).query(a.vertices)
    ba, _ = cKDTree(a.vertices).query(b.vertices)
    return float((ab.sum() + ba.sum()) / (len(ab) + len(ba)))


def true_thickness(labels: Volume, bone: int, cartilage: int) -> float:
    """Mean cartilage thickness of a label map, mm, measured as the pipeline measures it."""
    from skel.mri.surface import mesh_from_mask
    from skel.mri.cartilage import interface

    data = np.asarray(labels.data)
    mesh = mesh_from_mask(data == bone, labels.affine)
    _, _, thickness = interface(mesh, data == cartilage, labels)
    return float(thickness.mean())


def score(labels: Volume, meshes: dict, thickness: dict, truth: Volume) -> list[dict]:
    """Per structure: Dice, surface distance (bones), thickness and its error (cartilage)."""
    from skel.mri.surface import mesh_from_mask
    from skel.pipeline.mri import CARTILAGE_OF, STRUCTURES

    estimate, expected = np.asarray(labels.data), np.asarray(truth.data)
    rows = []
    for code, name in STRUCTURES.items():
        row = {"structure": name, "dice": dice(estimate == code, expected == code),
               "surface_mm": float("nan"), "thickness_mm": float("nan"),
               "true_thickness_mm": float("nan"), "thickness_error_mm": float("nan")}
        if code in CARTILAGE_OF and name in meshes:
            row["surface_mm"] = surface_distance(meshes[name],
                                                 mesh_from_mask(expected == code, truth.affine))
        if code in CARTILAGE_OF.values() and name in thickness:
            bone = next(b for b, c in CARTILAGE_OF.items() if c == code)
            row["thickness_mm"] = float(thickness[name]["mean_mm"])
            row["true_thickness_mm"] = true_thickness(truth, bone, code)
            row["thickness_error_mm"] = abs(row["thickness_mm"] - row["true_thickness_mm"])
        rows.append(row)
    return rows


def read_segmentation(folder) -> tuple[Volume, dict, dict, dict]:
    """A folder written by `skel.pipeline.mri.write_outputs` -> (labels, bone meshes,
    thickness summaries, thickness maps ``name -> (points (N, 3) mm, thickness (N,) mm)``)."""
    from skel.io import read_mesh, read_volume
    from skel.pipeline.mri import CARTILAGE_OF, STRUCTURES

    folder = Path(folder)
    labels = read_volume(folder / "labels.nii.gz")
    meshes = {STRUCTURES[c]: read_mesh(folder / f"{STRUCTURES[c]}.ply") for c in CARTILAGE_OF
              if (folder / f"{STRUCTURES[c]}.ply").is_file()}
    with open(folder / "thickness.csv", newline="") as handle:
        thickness = {row["structure"]: {k: float(v) for k, v in row.items() if k != "structure"}
                     for row in csv.DictReader(handle)}
    maps = {}
    path = folder / "thickness_maps.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as archive:
            for key in archive.files:
                if key.endswith("_points"):
                    name = key.removesuffix("_points")
                    maps[name] = (archive[key], archive[f"{name}_mm"])
    return labels, meshes, thickness, maps


def thickness_figure(maps: dict, path, title: str) -> None:
    """Each cartilage's thickness over its bone interface, seen along the direction in which the
    interface is thinnest (its smallest principal axis), one shared colour scale in mm."""
    plt = pyplot()

    names = [n for n in ("femoral_cartilage", "tibial_cartilage", "patellar_cartilage")
             if n in maps and len(maps[n][1])]
    if not names:
        raise SkelError("no cartilage thickness map to draw", field="thickness_maps")
    top = max(float(np.percentile(maps[n][1], 99)) for n in names)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 4.2), squeeze=False)
    for ax, name in zip(axes[0], names):
        points, mm = maps[name]
        centred = points - points.mean(axis=0)
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        uv = centred @ vt[:2].T
        shown = ax.scatter(uv[:, 0], uv[:, 1], c=mm, s=2, cmap="viridis", vmin=0, vmax=top)
        ax.set_title(f"{name.replace('_', ' ')}\nmean {np.mean(mm):.2f} mm")
        ax.set_aspect("equal")
        ax.set_xlabel("mm")
    fig.colorbar(shown, ax=axes[0].tolist(), label="thickness (mm)", shrink=0.85)
    fig.suptitle(title)
    save_figure(fig, path)


def _score_table(rows: list[dict], caption: str) -> dict:
    return {"caption": caption,
            "header": ["structure", "Dice", "surface distance (mm)", "mean thickness (mm)",
                       "true thickness (mm)", "thickness error (mm)"],
            "rows": [[r["structure"].replace("_", " "), r["dice"], r["surface_mm"],
                      r["thickness_mm"], r["true_thickness_mm"], r["thickness_error_mm"]]
                     for r in rows]}


def phantom(out, *, folder, progress=None) -> dict:
    """Section "mri_phantom": the segmentation the demo made of the protocol phantom
    (``folder``: subject.nii.gz, truth_labels.nii.gz, segmentation/) scored against the
    phantom's labels, with contours over sagittal slices and the thickness maps."""
    from skel.io import read_volume
    from ..figures import contours

    out, folder = Path(out), Path(folder)
    labels, meshes, thickness, maps = read_segmentation(folder / "segmentation")
    truth = read_volume(folder / "truth_labels.nii.gz")
    if progress:
        progress(0, 3)
    rows = score(labels, meshes, thickness, truth)
    if progress:
        progress(1, 3)
    contour_png, contour_rel = figure_path(out, "mri_phantom_contours")
    contours(read_volume(folder / "subject.nii.gz"), labels, contour_png)
    if progress:
        progress(2, 3)
    map_png, map_rel = figure_path(out, "mri_phantom_thickness")
    thickness_figure(maps, map_png, "Protocol phantom: cartilage thickness found by Skel")
    if progress:
        progress(3, 3)
    bones = [r["dice"] for r in rows if "cartilage" not in r["structure"]]
    cartilage = [r["dice"] for r in rows if "cartilage" in r["structure"]]
    grid = "x".join(str(n) for n in labels.shape)
    voxel = " x ".join(f"{v:.2f}" for v in labels.spacing)
    text = (
        "The knee MRI sample scene (`sample_scenes/knee_mri`: the paper's protocol of 256x160 "
        "in-plane over 16x12 cm and 1.3 mm slices, fat-suppressed contrast, gadolinium skin "
        f"markers, Rician noise and a bias field; here on a {grid} grid of {voxel} mm voxels) "
        "segmented by the Blender add-on's *Segment Knee MRI* operator: rigid then elastic "
        "registration of a template of another shape, region growing of each bone from the "
        "warped template, marching cubes, and cartilage by the template's thickness prior "
        "plus the image's edges along the bone normals. Scored against "
        f"the phantom's own labels: bone Dice {min(bones):.3f}-{max(bones):.3f}, cartilage Dice "
        f"{min(cartilage):.3f}-{max(cartilage):.3f} (targets 0.97 and 0.85, set for the full "
        "protocol resolution, at which bench/bench_mri.py scores the phantom).")
    return section("mri_phantom", "MRI: the protocol phantom, segmented", text,
                   tables=[_score_table(rows, "Segmentation of the protocol phantom against its "
                                              "labels (thickness: mean along the bone normals)")],
                   figures=[{"path": contour_rel, "caption": "Sagittal slices of the phantom "
                             "with the contours Skel found"},
                            {"path": map_rel, "caption": "Cartilage thickness maps of the "
                             "phantom (mm)"}])


def real_dess(out, *, data_root, progress=None) -> dict:
    """Section "mri_dess": the real DESS knee (no manual labels) segmented with a template made
    from a manual OAI label map; femoral cartilage beside pyKNEEr's report."""
    from skel.io import read_volume
    from skel.synth.mri import dess_from_labels
    from ..figures import contours
    from skel.pipeline.mri import segment_knee, write_outputs

    out, root = Path(out), Path(data_root)
    scan = root / "knee_mri_dess" / "dicom_echo1"
    name, seed = DESS_TEMPLATE
    template_path = root / "knee_labels_oai" / f"{name}_labels.nii.gz"
    missing = [p for p in (scan, template_path) if not p.exists()]
    title = "MRI: a real knee (DESS)"
    if missing:
        return section("mri_dess", title, "Not run: " + ", ".join(f"`{p}`" for p in missing)
                       + " not found (set SKEL_DATA to the shared data folder).")
    subject = read_volume(scan)
    template_labels = oai_labels(root, name)
    template = dess_from_labels(template_labels, seed=seed)

    def step(what, done, total):
        if progress:
            progress(done, total)

    result = segment_knee(subject, template, template_labels, progress=step)
    folder = out / "knee_mri_dess"
    folder.mkdir(parents=True, exist_ok=True)
    write_outputs(folder / "segmentation", result, overwrite=True)
    contour_png, contour_rel = figure_path(out, "mri_dess_contours")
    contours(subject, result.labels, contour_png)
    map_png, map_rel = figure_path(out, "mri_dess_thickness")
    thickness_figure(result.thickness_maps, map_png,
                     "Real DESS knee: cartilage thickness found by Skel")
    if progress:
        progress(1, 1)
    femoral = result.thickness.get("femoral_cartilage", {})
    volume, mean = femoral.get("volume_mm3", float("nan")), femoral.get("mean_mm", float("nan"))
    rows = [["femoral cartilage volume (mm^3)", volume, PYKNEER["volume_mm3"],
             100 * (volume / PYKNEER["volume_mm3"] - 1)],
            ["femoral cartilage mean thickness (mm)", mean, PYKNEER["mean_mm"],
             100 * (mean / PYKNEER["mean_mm"] - 1)]]
    others = [[n.replace("_", " "), s["volume_mm3"], s["mean_mm"], s["edges_found"]]
              for n, s in result.thickness.items()]
    text = (
        f"`{scan.relative_to(root)}` (sagittal 3D DESS, {subject.shape[0]}x{subject.shape[1]}x"
        f"{subject.shape[2]} voxels) segmented with a template whose intensities are made from the "
        f"manual labels of OAI knee {name} (`skel.synth.mri.dess_from_labels`). There are no "
        "manual labels of this knee; pyKNEEr's report of its femoral cartilage is the only "
        f"reference. Skel's femoral cartilage volume differs from it by "
        f"{100 * (volume / PYKNEER['volume_mm3'] - 1):+.0f}% and its mean thickness by "
        f"{100 * (mean / PYKNEER['mean_mm'] - 1):+.0f}%.")
    if not abs(volume / PYKNEER["volume_mm3"] - 1) < 0.2:
        text += (" That is a failure, not a disagreement between tools: look at the contours, "
                 "where they leave the cartilage the template was misplaced. Two causes are "
                 "known (docs/limitations.md): real water-excitation DESS has dark marrow and "
                 "bright muscle, unlike the template's contrast, and this knee is more flexed "
                 "than the template, so one affine map cannot align femur and tibia together.")
    return section("mri_dess", title, text, tables=[
        {"caption": "Femoral cartilage of the real DESS knee: Skel beside pyKNEEr",
         "header": ["quantity", "Skel", "pyKNEEr", "difference (%)"], "rows": rows},
        {"caption": "Every cartilage Skel found (edges found: the share of rays along which an "
                    "edge ended the cartilage, else the prior thickness was kept)",
         "header": ["cartilage", "volume (mm^3)", "mean thickness (mm)", "edges found"],
         "rows": others}],
        figures=[{"path": contour_rel, "caption": "Sagittal slices of the real knee with the "
                  "contours Skel found"},
                 {"path": map_rel, "caption": "Cartilage thickness maps of the real knee (mm)"}],
        outputs=[str((folder / "segmentation").relative_to(out))])


__all__ = ["phantom", "real_dess", "score", "dice", "surface_distance", "true_thickness",
           "oai_labels", "read_segmentation", "thickness_figure", "PYKNEER"]
