"""Rigid fit (Spoor & Veldpaus): accuracy against noise and speed against frames.

Accuracy: an 8-marker cluster of radius ~80 mm observed with isotropic noise sigma; the
orientation error of the fit against the true pose, and the residual against its expectation
sigma * sqrt((3M - 6) / M). Speed: frames per second of the vectorised fit, which must grow
linearly in frames.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from common import best_of, report
from skel.geometry import fit_rigid, make_transform, rotation_angle_deg, transform_points


def main() -> None:
    rng = np.random.default_rng(0)
    m = 8
    local = rng.normal(scale=80.0, size=(m, 3))
    rows = []
    n = 20000
    T_true = make_transform(Rotation.random(n, random_state=1).as_matrix(),
                            rng.uniform(-500, 500, (n, 3)))
    clean = transform_points(T_true, local)
    for sigma in (0.0, 0.5, 1.0, 2.0, 5.0):
        T, rms = fit_rigid(local, clean + rng.normal(scale=sigma, size=clean.shape))
        angle = rotation_angle_deg(T_true[:, :3, :3], T[:, :3, :3])
        origin = np.linalg.norm(T[:, :3, 3] - T_true[:, :3, 3], axis=1)
        rows.append({"noise_mm": sigma, "orientation_err_deg_rms": float(np.sqrt(np.mean(
            angle**2))), "origin_err_mm_rms": float(np.sqrt(np.mean(origin**2))),
            "residual_mm_rms": float(np.sqrt(np.mean(rms**2))),
            "expected_residual_mm": sigma * np.sqrt((3 * m - 6) / m)})
    report("geometry_accuracy", f"Rigid fit accuracy ({m} markers, {n} frames)", rows)

    speed = []
    for frames in (1_000, 10_000, 100_000):
        poses = make_transform(Rotation.random(frames, random_state=2).as_matrix(),
                               np.zeros((frames, 3)))
        observed = transform_points(poses, local) + rng.normal(size=(frames, m, 3))
        observed[rng.random((frames, m)) < 0.05] = np.nan  # 5% of markers unseen
        seconds = best_of(lambda: fit_rigid(local, observed))
        speed.append({"frames": frames, "markers": m, "seconds": seconds,
                      "frames_per_s": frames / seconds})
    report("geometry_speed", "Rigid fit speed (5% of markers missing)", speed)


if __name__ == "__main__":
    main()
