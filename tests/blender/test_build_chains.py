"""skel.build_chains: a user's trial and `skel mri` folder to keyed Table 1 chains, as `skel
chain` builds them, on the knee sample (a perfect `skel mri` folder from the phantom's truth)."""

from __future__ import annotations

import numpy as np
import pytest

# At the reference frame the chain is the fit of the MRI marker centres to the 8 skin markers
# of each cluster: with 0.3 mm marker noise its error at the bone is a few tenths of a mm
# (0.2-0.3 mm on this sample); Blender's float32 keys add ~1e-3 mm. 2 mm leaves room for the
# noise draw without hiding a wrong marker pair or frame (those are cm).
KNEE_TOL_MM = 2.0
METHODS = ("rigid", "pct")


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    from skel.synth.samples import write_knee_sample

    return write_knee_sample(tmp_path_factory.mktemp("knee"), mri_folder=True, duration_s=2.0)


def _settings(bpy, sample, out, *, thigh=None):
    from skel.synth.samples import KNEE_SAMPLE_SEGMENTS

    settings = bpy.context.scene.skel
    settings.chain_trial = str(sample["trial"])
    settings.chain_mri = str(sample["mri"])
    settings.chain_thigh = ",".join(thigh or KNEE_SAMPLE_SEGMENTS["thigh"])
    settings.chain_shank = ",".join(KNEE_SAMPLE_SEGMENTS["shank"])
    settings.chain_methods = ",".join(METHODS)
    settings.chain_out = str(out)
    return settings


def test_build_chains_writes_the_study_and_keys_chains_that_match_the_truth(
        bpy, sample, tmp_path, fcurves):
    from skel.io.chains import read_study
    from skel.io import read_markers

    out = tmp_path / "trial_CHAINS.npz"
    settings = _settings(bpy, sample, out)
    assert bpy.ops.skel.build_chains() == {'FINISHED'}

    study = read_study(out)
    assert tuple(study.methods) == METHODS
    assert set(study.segments) == {"thigh", "shank"} and study.fixed == "shank"
    assert settings.chains_path == str(out)
    assert "RMS" in settings.status and "rigid, pct" in settings.status, settings.status

    # Keyed as Import Chains keys it: every link of each segment, over the trial's frames.
    n = len(read_markers(sample["trial"]).time)
    scene = bpy.context.scene
    assert len(study.time) == n and scene.frame_end == scene.frame_start + n - 1
    root = bpy.data.objects[study.name]
    assert root["skel_kind"] == "chain_study" and list(root["skel_methods"]) == list(METHODS)
    for segment in ("thigh", "shank"):
        parent = root
        for name, _ in reversed(study.chains["rigid"][segment].links):
            obj = bpy.data.objects[f"{segment}: {name}"]
            assert obj.parent == parent, obj.name
            parent = obj
        moving = bpy.data.objects[f"{segment}: MoCap bone(t) -> MoCap global(t)"]
        for fcurve in fcurves(moving):
            frames = [k.co[0] for k in fcurve.keyframe_points]
            assert frames == list(range(scene.frame_start, scene.frame_start + n)), fcurve

    # At the reference frame (0), each bone sits where the phantom's truth puts it.
    truth = np.load(sample["truth"], allow_pickle=False)
    lab = np.array(root.matrix_world)        # the lab's up axis on Blender's Z
    for method in METHODS:
        assert bpy.ops.skel.set_method(method=method) == {'FINISHED'}
        scene.frame_set(scene.frame_start)
        for segment, bone in (("thigh", "femur"), ("shank", "tibia")):
            mesh = bpy.data.objects[f"{segment} {bone}"]
            centre_m = np.append(np.mean([v.co for v in mesh.data.vertices], axis=0), 1.0)
            got_mm = (np.array(mesh.matrix_world) @ centre_m)[:3] * 1000.0
            T = truth[f"T_mocapglobal_mrglobal/{segment}"][0]
            want_mm = (lab[:3, :3] @ (T @ np.append(centre_m[:3] * 1000.0, 1.0))[:3])
            error = np.linalg.norm(got_mm - want_mm)
            assert error < KNEE_TOL_MM, f"{method} {segment}: {error:.2f} mm"


def test_a_marker_not_in_the_trial_is_named_and_nothing_is_made(bpy, sample, tmp_path):
    from skel.synth.samples import KNEE_SAMPLE_SEGMENTS

    out = tmp_path / "bad_CHAINS.npz"
    thigh = KNEE_SAMPLE_SEGMENTS["thigh"][:-1] + ["RTHI99"]
    settings = _settings(bpy, sample, out, thigh=thigh)
    objects = len(bpy.data.objects)
    with pytest.raises(RuntimeError, match="RTHI99") as error:
        bpy.ops.skel.build_chains()
    assert "Thigh / Shank Markers" in str(error.value) and "\n" not in str(error.value).strip()
    assert "RTHI99" in settings.status
    assert not out.exists() and len(bpy.data.objects) == objects


def test_an_existing_output_is_refused_before_the_work(bpy, sample, tmp_path):
    out = tmp_path / "old_CHAINS.npz"
    out.write_bytes(b"the user's")
    settings = _settings(bpy, sample, out)
    with pytest.raises(RuntimeError, match="exists already"):
        bpy.ops.skel.build_chains()
    assert out.read_bytes() == b"the user's"
    settings.chain_trial = ""
    with pytest.raises(RuntimeError, match="Choose a trial"):
        bpy.ops.skel.build_chains()
