"""Rigid surface registration on real bone surfaces with known transforms; Open3D beside it.

Surfaces: femur (label 1) and tibia (label 3) of the manual OAI label map 9014797_00m
(../shared/data/knee_labels_oai), each mask smoothed by a Gaussian of sigma 0.7 mm (the largest
voxel side: it removes the voxel staircase, whose face normals would otherwise be off by up to
45 deg) and meshed by marching cubes at 0.5 in voxel indices, then carried to world RAS mm by the
(oblique) affine.

Each trial: template = 50k area-uniform samples of the surface. Subject = another 50k samples
(no point has an exact partner), its shaft cut so that 75% of the points remain (a cut across
the S-I axis of the scan: the template's shaft is longer than the subject's field of view),
with isotropic Gaussian noise of
0.15 mm (half the in-plane voxel of the DESS scans), moved by a known transform: a rotation of
10-30 deg about a random axis through the template's centroid and a shift of 10-30 mm in a random
direction (the first two trials of each bone exactly 30 deg and 30 mm). Errors: the rotation
angle of T_est^-1 T_true (deg) and the distance between the true
and estimated images of the template's centroid (mm; independent of where the scanner origin is).

Methods, all from the same data, one thread each (OMP_NUM_THREADS=1 set below, before Open3D is
imported); wall and CPU time, shortest of 5 interleaved rounds:
- ``skel moments``: `register_rigid` with its own initialisation (the race of 25 starts), total
  time.
- ``skel from start``: `register_rigid(T_init=start)`, ``start`` = `initial_alignment` (the race's
  winner), the time of the refinement alone.
- ``open3d from start``: Open3D's point-to-plane ICP (registration_icp with
  TransformationEstimationPointToPlane and a Huber kernel of k = 1.345 x the noise sigma, the
  same loss as Skel's) from the same start, target normals given, max correspondence distance
  = 3 x the subject's point spacing (the floor Skel's adaptive gate converges to), stopping at
  relative fitness and RMSE change 1e-6 or 50 iterations (Skel's max_iter).
- ``open3d from identity``: the same, from the raw 10-30 deg / 10-30 mm offset (no
  initialisation), with a 10 mm correspondence distance: what the initialisation is for.
Open3D is optional (a bench-only dependency): without it its rows say so. A second table counts
the successes of the default `register_rigid` from exactly 30 deg / 30 mm over 20 random axes.

Nothing here is tuned to the data file: smoothing from the voxel size, noise from the scanner
resolution, gates from the point spacing, loss from the noise.
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy.ndimage import gaussian_filter  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402
from skimage.measure import marching_cubes  # noqa: E402

from common import report  # noqa: E402
from skel.io import read_volume  # noqa: E402
from skel.mri.rigid import initial_alignment, register_rigid, surface_points  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.environ.get("SKEL_DATA", os.path.join(os.path.dirname(ROOT), "shared", "data"))
LABELS = os.path.join(DATA, "knee_labels_oai", "9014797_00m_labels.nii.gz")
# label code and the direction of the shaft in RAS (femur superior, tibia inferior)
BONES = {"femur": (1, 1.0), "tibia": (3, -1.0)}
N_POINTS = 50_000
NOISE_MM = 0.15
KEEP_FRACTION = 0.75
TRIALS = 6
BASIN_TRIALS = 20
REPEAT = 5  # timing rounds per trial; the shortest counts (the least disturbed)
TARGET_DEG, TARGET_MM = 0.5, 0.5


def load_open3d():
    """Open3D's module, or None. Its wheel links libusb; if the system lacks it, the PyPI package
    libusb-package provides the library (bench venv only)."""
    try:
        import open3d
        return open3d
    except ImportError as exc:
        if "libusb" not in str(exc):
            return None
    try:
        import ctypes

        import libusb_package
        ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)
        import open3d
        return open3d
    except (ImportError, OSError):
        return None


def bone_surface(volume, code):
    """Vertices (world RAS mm) and outward CCW faces of a smoothed label."""
    zooms = np.sqrt(np.sum(volume.affine[:3, :3] ** 2, axis=0))
    mask = np.pad(volume.data == code, 2).astype(np.float32)
    smooth = gaussian_filter(mask, sigma=max(zooms) / zooms)
    verts, faces, _, _ = marching_cubes(smooth, 0.5)
    verts = (verts - 2) @ volume.affine[:3, :3].T + volume.affine[:3, 3]
    # orient outward: the signed volume sum (v0 . (v1 x v2)) / 6 must be positive
    v0, v1, v2 = (verts[faces[:, k]] for k in range(3))
    if np.einsum("ij,ij->", v0, np.cross(v1, v2)) < 0:
        faces = faces[:, ::-1]
    return verts, faces


def trial_data(verts, faces, template, shaft, trial, limit=False):
    """The subject cloud of one trial and its true transform (R, t); ``limit``: 30 deg / 30 mm."""
    rng = np.random.default_rng(1000 + trial)
    points, normals = surface_points(verts, faces, N_POINTS, seed=2000 + trial)
    centre = template[0].mean(axis=0)
    along_shaft = shaft * points[:, 2]
    keep = along_shaft < np.quantile(along_shaft, KEEP_FRACTION)
    points, normals = points[keep], normals[keep]
    axis, direction = rng.normal(size=(2, 3))
    # the first two trials at the limit, the others anywhere from 10 to 30 deg / mm
    angle_deg, shift_mm = (30.0, 30.0) if trial < 2 or limit else rng.uniform(10.0, 30.0, 2)
    R = Rotation.from_rotvec(np.radians(angle_deg) * axis / np.linalg.norm(axis)).as_matrix()
    t = centre - R @ centre + shift_mm * direction / np.linalg.norm(direction)
    fixed = (points + rng.normal(scale=NOISE_MM, size=points.shape)) @ R.T + t
    return fixed, normals @ R.T, R, t, centre


def pose_errors(T, R, t, centre):
    angle = np.degrees(Rotation.from_matrix(T[:3, :3].T @ R).magnitude())
    return float(angle), float(np.linalg.norm(T[:3, :3] @ centre + T[:3, 3] - (R @ centre + t)))


def open3d_icp(o3d, moving, moving_normals, fixed, fixed_normals, T0, distance_mm, out, key):
    """A callable running Open3D's point-to-plane ICP; it stores the transform in out[key]."""
    reg = o3d.pipelines.registration
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(moving))
    source.normals = o3d.utility.Vector3dVector(moving_normals)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(fixed))
    target.normals = o3d.utility.Vector3dVector(fixed_normals)
    estimation = reg.TransformationEstimationPointToPlane(reg.HuberLoss(k=1.345 * NOISE_MM))
    criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6,
                                          max_iteration=50)

    def run():
        out[key] = np.asarray(reg.registration_icp(source, target, distance_mm, T0, estimation,
                                                   criteria).transformation)
    return run


def timed(runs: dict, repeat: int) -> dict:
    """Shortest wall and CPU (process) seconds of each callable over ``repeat`` rounds, the
    callables interleaved so that a busy neighbour on the shared machine slows all of them alike.
    CPU time counts every thread of the process, so a multi-threaded Open3D would not gain."""
    best = {name: [np.inf, np.inf] for name in runs}
    for _ in range(repeat):
        for name, fn in runs.items():
            wall, cpu = time.perf_counter(), time.process_time()
            fn()
            best[name][0] = min(best[name][0], time.perf_counter() - wall)
            best[name][1] = min(best[name][1], time.process_time() - cpu)
    return best


def summarise(bone, method, errs, times):
    if not errs:
        absent = "absent (pip install open3d into the bench venv)"
        return {"bone": bone, "method": method, "trials": 0, "rot_err_deg_median": absent,
                "rot_err_deg_max": "", "trans_err_mm_median": "", "trans_err_mm_max": "",
                "success": "", "wall_s_median": "", "cpu_s_median": ""}
    rot, trans = np.array(errs).T
    wall, cpu = np.array(times).T
    return {"bone": bone, "method": method, "trials": len(errs),
            "rot_err_deg_median": float(np.median(rot)), "rot_err_deg_max": float(rot.max()),
            "trans_err_mm_median": float(np.median(trans)),
            "trans_err_mm_max": float(trans.max()),
            "success": f"{np.sum((rot <= TARGET_DEG) & (trans <= TARGET_MM))}/{len(errs)}",
            "wall_s_median": float(np.median(wall)), "cpu_s_median": float(np.median(cpu))}


def basin(bone, verts, faces, template, shaft):
    """Success of the default registration from exactly 30 deg / 30 mm, random axes."""
    errs = []
    for trial in range(BASIN_TRIALS):
        fixed, fixed_normals, R, t, centre = trial_data(verts, faces, template, shaft,
                                                        100 + trial, limit=True)
        fit = register_rigid(*template, fixed, fixed_normals)
        errs.append(pose_errors(fit.T_fixed_moving, R, t, centre))
    rot, trans = np.array(errs).T
    return {"bone": bone, "trials": BASIN_TRIALS, "rot_err_deg_max": float(rot.max()),
            "trans_err_mm_max": float(trans.max()),
            "success": f"{np.sum((rot <= TARGET_DEG) & (trans <= TARGET_MM))}/{BASIN_TRIALS}"}


def main() -> None:
    o3d = load_open3d()
    volume = read_volume(LABELS)
    rows, ratios, basins = [], [], []
    for bone, (code, shaft) in BONES.items():
        verts, faces = bone_surface(volume, code)
        template = surface_points(verts, faces, N_POINTS, seed=1)
        basins.append(basin(bone, verts, faces, template, shaft))
        results = {m: ([], []) for m in ("skel moments", "skel from start", "open3d from start",
                                         "open3d from identity")}
        for trial in range(TRIALS):
            fixed, fixed_normals, R, t, centre = trial_data(verts, faces, template, shaft,
                                                            trial)
            _, start = initial_alignment(*template, fixed, fixed_normals)
            out = {}
            runs = {"skel moments": lambda: out.__setitem__("skel moments", register_rigid(
                        *template, fixed, fixed_normals).T_fixed_moving),
                    "skel from start": lambda: out.__setitem__("skel from start", register_rigid(
                        *template, fixed, fixed_normals, T_init=start).T_fixed_moving)}
            if o3d is not None:
                spacing = float(np.median(cKDTree(fixed).query(fixed[::10], k=2)[0][:, 1]))
                runs["open3d from start"] = open3d_icp(o3d, *template, fixed, fixed_normals,
                                                       start, 3.0 * spacing, out,
                                                       "open3d from start")
            times = timed(runs, REPEAT)
            if o3d is not None:  # slow and far from the point: once
                times.update(timed({"open3d from identity": open3d_icp(
                    o3d, *template, fixed, fixed_normals, np.eye(4), 10.0, out,
                    "open3d from identity")}, 1))
            for method, (wall, cpu) in times.items():
                results[method][0].append(pose_errors(out[method], R, t, centre))
                results[method][1].append((wall, cpu))
            if o3d is not None:
                ratios.append((times["skel from start"][0] / times["open3d from start"][0],
                               times["skel from start"][1] / times["open3d from start"][1]))
        rows += [summarise(bone, method, *results[method]) for method in results]
    extra = {"points": N_POINTS, "noise_mm": NOISE_MM, "subject_kept_fraction": KEEP_FRACTION,
             "threads": os.environ.get("OMP_NUM_THREADS"),
             "open3d": None if o3d is None else o3d.__version__}
    if ratios:
        wall, cpu = np.array(ratios).T
        extra.update(ratio_wall_median=float(np.median(wall)), ratio_wall_max=float(wall.max()),
                     ratio_cpu_median=float(np.median(cpu)), ratio_cpu_max=float(cpu.max()))
        print(f"time skel / open3d from the same start (target <= 1.0): wall median "
              f"{np.median(wall):.2f} max {wall.max():.2f}; CPU median {np.median(cpu):.2f} "
              f"max {cpu.max():.2f}")
    else:
        print("open3d: absent (a bench-only dependency: pip install open3d into a separate venv)")
    report("mri_rigid", f"Rigid surface registration, {N_POINTS} points, real femur/tibia, "
           f"{TRIALS} known transforms each (10-30 deg, 10-30 mm), noise {NOISE_MM} mm, subject "
           f"cropped to {KEEP_FRACTION:.0%}", rows, **extra)
    report("mri_rigid_basin", f"Rigid registration from exactly 30 deg / 30 mm (random axes and "
           f"directions), init='moments', target {TARGET_DEG} deg / {TARGET_MM} mm", basins)


if __name__ == "__main__":
    main()
