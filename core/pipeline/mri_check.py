"""registration_check.png of `skel mri`: the template's labels over the subject at each
registration stage (docs/mri.md, "The registration check").

Apart from the pipeline because it draws with matplotlib, which the `skel` command has and the
Blender extension does not bundle (blender_manifest.toml leaves this file out of the zip; the
add-on's outputs then have no PNG).
"""

from __future__ import annotations

import numpy as np

from ..types import Volume
from .mri import STRUCTURES


def write_check_png(path, subject: Volume, stages: dict, *, every: int = 10) -> None:
    """registration_check.png: every ``every``-th sagittal slice of the subject that the
    template's bones reach, with the template's labels over it at each registration stage (one
    row per stage)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = np.asarray(subject.data)
    axis = int(np.argmax(np.abs(np.asarray(subject.affine)[0, :3])))   # left-right

    def sagittal(volume, index):      # a view of one slice (np.take would gather a copy)
        return np.moveaxis(volume, axis, 0)[index]

    reached = np.zeros(subject.shape[axis], bool)
    for labels in stages.values():
        reached |= np.moveaxis(labels > 0, axis, 0).any(axis=(1, 2))
    hits = np.flatnonzero(reached)
    picks = hits[::every] if hits.size else np.array([subject.shape[axis] // 2])
    rest = [a for a in range(3) if a != axis]
    world = np.asarray(subject.affine)[:3, :3]
    up = max(rest, key=lambda a: abs(world[2, a]))
    right = next(a for a in rest if a != up)

    def oriented(plane):              # superior up, anterior to the right
        plane = plane if rest.index(up) == 0 else plane.T
        plane = plane[::-1] if world[2, up] < 0 else plane
        return plane[:, ::-1] if world[1, right] < 0 else plane

    colours = {1: "tab:red", 2: "gold", 3: "tab:blue", 4: "cyan", 5: "tab:green",
               6: "magenta"}
    fig, axes = plt.subplots(len(stages), len(picks), squeeze=False,
                             figsize=(2.6 * len(picks), 2.8 * len(stages)))
    vmax = float(np.percentile(data[::2, ::2, ::2], 99.5))   # every 8th voxel is plenty
    for row, (stage, labels) in enumerate(stages.items()):
        for col, index in enumerate(picks):
            ax = axes[row, col]
            ax.imshow(oriented(sagittal(data, index).astype(float)), cmap="gray",
                      origin="lower", vmax=vmax)
            plane = oriented(sagittal(labels, index))
            for code, colour in colours.items():
                if (plane == code).any():
                    ax.contour((plane == code).astype(float), levels=[0.5], colors=colour,
                               linewidths=0.7)
            ax.set_title(f"{stage}, slice {index}", fontsize=8)
            ax.axis("off")
    handles = [plt.Line2D([], [], color=c, label=STRUCTURES[k]) for k, c in colours.items()]
    fig.legend(handles=handles, loc="lower center", ncol=6, fontsize=8)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=80)
    plt.close(fig)


__all__ = ["write_check_png"]
