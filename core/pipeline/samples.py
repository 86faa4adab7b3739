"""The sample scenes of `skel render` as files: CHAINS.npz for knee flexion, SHAPES.npz (and its
ground truth) for the shoe, torso and face, made once into a cache folder.

They come from `core.synth`, which a Skel checkout and the Blender extension both have (a pip
install of the wheel does too); where it is missing the request fails with a SkelError that
says so.
"""

from __future__ import annotations

import sys
from pathlib import Path

from ..errors import SkelError
from .render_args import SAMPLES

# The sample reconstructions' method: the one that recovers each best on its sample scene
# (normalised 3D error at 120 frames: shoe 0.39 with Bregler against 1.15 with BMM).
SAMPLE_NRSFM = {"shoe": "bregler", "torso": "bregler", "face": "bmm"}


def _synth_available() -> bool:
    import importlib.util

    return importlib.util.find_spec(f"{__package__.rpartition('.')[0]}.synth") is not None


def sample_files(name: str, cache, *, overwrite: bool = False) -> tuple[Path, Path | None]:
    """``(file to render, ground truth or None)`` of sample ``name``, made into ``cache`` unless
    it is there already."""
    if name not in SAMPLES:
        raise SkelError(f"unknown sample {name!r}; expected one of {', '.join(SAMPLES)}",
                        field="scene")
    cache = Path(cache)
    if name == "knee_flexion":
        path, truth = cache / SAMPLE_DATA["chains"], None
        todo = overwrite or not path.is_file()
    else:
        path, truth = cache / f"{name}_SHAPES.npz", cache / f"{name}_TRUTH.npz"
        todo = overwrite or not (path.is_file() and truth.is_file())
    if not todo:
        return path, truth
    if not _synth_available():
        raise SkelError("the sample scenes are made by core.synth, which this installation "
                        "lacks; make them with `skel render` from a Skel checkout, or render a "
                        "CHAINS.npz or SHAPES.npz file", field="scene")
    cache.mkdir(parents=True, exist_ok=True)
    if name == "knee_flexion":
        from .chains import knee_flexion_study, write_study

        write_study(path, knee_flexion_study(), overwrite=True)
        return path, None
    from .shapes import sample_reconstruction, write_shapes_npz

    method = SAMPLE_NRSFM[name]
    estimate, true_shapes, error = sample_reconstruction(name, method=method)
    write_shapes_npz(path, estimate, method=method, overwrite=True)
    write_shapes_npz(truth, true_shapes, method="truth", overwrite=True)
    print(f"{name}: reconstructed with {method}, normalised 3D error {error:.3f}",
          file=sys.stderr)
    return path, truth


# What `write_sample_data` writes, relative to its folder: the inputs of every panel stage.
SAMPLE_DATA = {
    "mri_subject": "knee_mri/subject.nii.gz",
    "mri_template_scan": "knee_mri/template.nii.gz",
    "mri_template_labels": "knee_mri/template_labels.nii.gz",
    "markers": "knee_flexion/markers.c3d",
    "chains": "knee_flexion_CHAINS.npz",
}


def write_sample_data(folder, *, overwrite: bool = False) -> dict[str, Path]:
    """Write the bundled sample data into ``folder`` as a user's own files would be: a knee
    MRI (subject, and a template of another shape with its labels; NIfTI at half the paper's
    in-plane resolution), the knee flexion skin-marker trial (C3D) and its chains (CHAINS.npz).

    Files already there are kept unless ``overwrite``. Returns ``{role: path}`` (SAMPLE_DATA).
    """
    if not _synth_available():
        raise SkelError("the sample data is made by core.synth, which this installation lacks",
                        field="samples")
    from ..io import write_markers, write_volume
    from ..synth.markers import knee_flexion_trial
    from ..synth.mri import knee_phantom

    folder = Path(folder)
    paths = {role: folder / name for role, name in SAMPLE_DATA.items()}
    for path in paths.values():
        path.parent.mkdir(parents=True, exist_ok=True)
    if overwrite or not paths["mri_subject"].is_file():
        write_volume(paths["mri_subject"], knee_phantom(seed=0, variant="subject",
                                                        scale=0.5).volume, overwrite=True)
    if overwrite or not (paths["mri_template_scan"].is_file()
                         and paths["mri_template_labels"].is_file()):
        template = knee_phantom(seed=1, variant="template", scale=0.5)
        write_volume(paths["mri_template_scan"], template.volume, overwrite=True)
        write_volume(paths["mri_template_labels"], template.labels, overwrite=True)
    if overwrite or not paths["markers"].is_file():
        trial = knee_flexion_trial(seed=0, rate_hz=30.0, max_flexion_deg=60.0,
                                   artefact_mm=15.0, noise_mm=0.3)
        write_markers(paths["markers"], trial, overwrite=True)
    sample_files("knee_flexion", folder, overwrite=overwrite)
    return paths


__all__ = ["sample_files", "write_sample_data", "SAMPLE_DATA", "SAMPLE_NRSFM"]
