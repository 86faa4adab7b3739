"""Figures a person would rather look at than read: matplotlib, written to PNG atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from skel.io.atomic import atomic_path
from skel.types import Volume
from skel.pipeline.mri import STRUCTURES

#: Colours of the OAI structures in every figure.
COLOURS = {1: "tab:blue", 2: "tab:red", 3: "tab:green", 4: "tab:orange", 5: "tab:purple",
           6: "tab:pink"}


def contours(volume: Volume, labels: Volume, path: Path, n: int = 4) -> None:
    """Sagittal slices through the femoral cartilage of ``labels`` (OAI codes, on the grid of
    ``volume``), each structure's contour over the image; ``path`` is replaced if it exists."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)

    data, lab = np.asarray(volume.data), np.asarray(labels.data)
    # the sagittal axis: the voxel axis most aligned with world x (left-right)
    axis = int(np.argmax(np.abs(np.asarray(volume.affine)[0, :3])))
    vmax = float(np.percentile(data, 99.5))

    def sagittal(values, index):            # a view of one slice (np.take gathers a copy)
        return np.moveaxis(values, axis, 0)[index]

    hits = np.flatnonzero(np.moveaxis(lab == 2, axis, 0).any(axis=(1, 2)))
    picks = np.linspace(hits[0], hits[-1], n + 2)[1:-1].astype(int) if hits.size \
        else np.linspace(0, data.shape[axis] - 1, n + 2)[1:-1].astype(int)
    fig, axes = plt.subplots(1, n, figsize=(4 * n, 4.4))
    colours = COLOURS
    # the other two voxel axes shown as anterior to the right and superior up
    rest = [a for a in range(3) if a != axis]
    world = np.asarray(volume.affine)[:3, :3]
    up = max(rest, key=lambda a: abs(world[2, a]))
    right = next(a for a in rest if a != up)

    def oriented(plane):                    # plane axes: rest[0], rest[1] -> (up, right)
        plane = plane if rest.index(up) == 0 else plane.T
        if world[2, up] < 0:
            plane = plane[::-1]
        if world[1, right] < 0:
            plane = plane[:, ::-1]
        return plane

    for ax, index in zip(axes, picks):
        ax.imshow(oriented(sagittal(data, index).astype(float)), cmap="gray", origin="lower",
                  vmax=vmax)
        for code, colour in colours.items():
            mask = oriented(sagittal(lab, index) == code)
            if mask.any():
                ax.contour(mask.astype(float), levels=[0.5], colors=colour, linewidths=0.8)
        ax.set_title(f"slice {index}")
        ax.axis("off")
    handles = [plt.Line2D([], [], color=c, label=STRUCTURES[k]) for k, c in colours.items()]
    fig.legend(handles=handles, loc="lower center", ncol=6, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


__all__ = ["contours", "COLOURS"]
