"""`skel chain`: a trial and a `skel mri` folder on disk to CHAINS.npz, through the command line.

The sample is written as a user's files (`write_knee_sample`); the MRI folder is the perfect one
made from the phantom's truth, so the chain's error is the markers' noise alone.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel.cli import main
from skel.geometry import invert_transform, transform_points
from skel.io import read_markers, write_points_csv
from skel.io.chains import read_study
from skel.io.npz import load_arrays
from skel.io.points import read_mri_markers_csv
from skel.mocap.kinematics import knee_angles
from skel.synth.samples import KNEE_SAMPLE_SEGMENTS, write_knee_sample

NOISE_MM = 0.3
SEGMENTS = [arg for seg, names in KNEE_SAMPLE_SEGMENTS.items()
            for arg in ("--segment", f"{seg}={','.join(names)}")]


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    folder = tmp_path_factory.mktemp("knee")
    paths = write_knee_sample(folder, duration_s=2.0, artefact_mm=0.0, noise_mm=NOISE_MM,
                              mri_folder=True)
    # the scan's markers in another order and under other numbers than the truth's
    true = read_mri_markers_csv(paths["mri"] / "markers.csv")     # thigh 1-8, shank 1-8
    order = np.random.default_rng(1).permutation(len(true))
    truth_names = list(true)
    shuffled = {f"MRI{k + 1}": true[truth_names[i]] for k, i in enumerate(order)}
    write_points_csv(paths["mri"] / "markers.csv", shuffled, overwrite=True)
    owner = {f"MRI{k + 1}": (KNEE_SAMPLE_SEGMENTS["thigh"] + KNEE_SAMPLE_SEGMENTS["shank"])[i]
             for k, i in enumerate(order)}
    return paths, owner


def run_chain(sample, out, *extra):
    paths, _ = sample
    return main(["chain", str(paths["trial"]), "--mri", str(paths["mri"]), *SEGMENTS,
                 "--out", str(out), *extra])


@pytest.fixture(scope="module")
def rigid_chain(sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "CHAINS.npz"
    assert run_chain(sample, out, "--methods", "rigid,pct") == 0
    return read_study(out)


def tolerance(points, sigma, at, k=5.0):
    """k-sigma bounds of a rigid fit of ``points`` with ``sigma`` per coordinate, twice (the
    trial's frame and the reference posture the MRI markers are fitted to): the rotation (rad)
    and the displacement of the point ``at`` (mm)."""
    centred = points - points.mean(axis=0)
    J = np.sum(centred ** 2) * np.eye(3) - centred.T @ centred
    theta = np.sqrt(2) * sigma / np.sqrt(np.linalg.eigvalsh(J)[0])
    shift = np.sqrt(2) * sigma * np.sqrt(3 / len(points))
    return k * theta, k * (shift + theta * np.linalg.norm(at - points.mean(axis=0)))


def test_chain_from_files_equals_the_true_transform(sample, rigid_chain):
    paths, _ = sample
    truth = load_arrays(paths["truth"])
    markers = read_markers(paths["trial"])
    # each cluster at the reference frame, carried into the scanner by the truth
    clusters = {seg: transform_points(invert_transform(truth[f"T_mocapglobal_mrglobal/{seg}"][0]),
                                      markers.select(names).xyz[0])
                for seg, names in KNEE_SAMPLE_SEGMENTS.items()}
    # the joint line lies between the two clusters (35-65 mm above and below it)
    knee = 0.5 * (clusters["thigh"].mean(axis=0) + clusters["shank"].mean(axis=0))
    for seg in KNEE_SAMPLE_SEGMENTS:
        T_true = truth[f"T_mocapglobal_mrglobal/{seg}"]
        T = rigid_chain.chains["rigid"][seg].compose().matrix
        max_angle, max_mm = tolerance(clusters[seg], NOISE_MM, knee)
        error = invert_transform(T_true) @ T
        angle = Rotation.from_matrix(error[:, :3, :3]).magnitude()
        moved = transform_points(error, np.broadcast_to(knee, (len(T), 1, 3)))[:, 0] - knee
        assert angle.max() < max_angle, (seg, np.degrees(angle.max()), np.degrees(max_angle))
        assert np.linalg.norm(moved, axis=1).max() < max_mm, seg


def test_shuffled_labels_are_matched(sample, capsys, tmp_path):
    _, owner = sample
    assert run_chain(sample, tmp_path / "C.npz", "--methods", "rigid") == 0
    out = capsys.readouterr().out
    for mri_name, mocap in owner.items():
        assert f"{mri_name}={mocap}" in out
    assert "registration RMS" in out and "not in the scan" not in out


def test_chain_keeps_the_meshes_and_the_time_base(sample, rigid_chain):
    paths, _ = sample
    markers = read_markers(paths["trial"])
    np.testing.assert_allclose(rigid_chain.time, markers.time)
    assert rigid_chain.methods == ("rigid", "pct")
    assert [m.name for m in rigid_chain.meshes["thigh"]][:1] == ["femur"]
    assert [m.name for m in rigid_chain.meshes["shank"]][:1] == ["tibia"]
    assert rigid_chain.fixed == "shank"


def test_knee_angles_equal_those_of_skel_correct_with_the_mri_frames(sample, rigid_chain,
                                                                    tmp_path):
    # skel correct gives the bone poses; the chain's constant links carry each bone frame to
    # the MRI anatomical frame; Grood & Suntay on the product is the chain's knee
    paths, _ = sample
    poses = tmp_path / "POSES.npz"
    assert main(["correct", str(paths["trial"]), *SEGMENTS, "--method", "rigid",
                 "--out", str(poses)]) == 0
    with np.load(poses, allow_pickle=False) as data:
        T_bone = {seg: data[f"T_world_{seg}"] for seg in ("thigh", "shank")}
    T_anat = {}
    for seg, chain in rigid_chain.chains["rigid"].items():
        T_world_mranat = chain.compose().matrix @ invert_transform(chain.T_mranat_mrglobal.matrix)
        T_bone_anat = invert_transform(T_bone[seg]) @ T_world_mranat
        np.testing.assert_allclose(T_bone_anat, np.broadcast_to(T_bone_anat[0], T_bone_anat.shape),
                                   atol=1e-8)                     # constant, as it must be
        T_anat[seg] = T_bone[seg] @ T_bone_anat[0]
    expected = knee_angles(T_anat["thigh"], T_anat["shank"], "right").as_dict()
    for key, values in expected.items():
        np.testing.assert_allclose(rigid_chain.knee["rigid"][key], values, atol=1e-6)
    # and the knee is near extended at the reference, as the trial starts
    assert abs(rigid_chain.knee["rigid"]["flexion_deg"][0]) < 6.0


def test_marker_outside_the_scan_and_a_spurious_one(sample, capsys, tmp_path):
    paths, owner = sample
    mri = tmp_path / "mri"
    mri.mkdir()
    for ply in paths["mri"].glob("*.ply"):
        (mri / ply.name).write_bytes(ply.read_bytes())
    points = read_mri_markers_csv(paths["mri"] / "markers.csv")
    lost = next(name for name, mocap in owner.items() if mocap == "RTHI3")
    del points[lost]
    points["MRI40"] = np.array([300.0, 300.0, 300.0])
    write_points_csv(mri / "markers.csv", points)
    out = tmp_path / "C.npz"
    assert main(["chain", str(paths["trial"]), "--mri", str(mri), *SEGMENTS, "--methods",
                 "rigid", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "not in the scan: RTHI3" in text and "MRI40" not in text


def test_marker_map_overrides(sample, rigid_chain, tmp_path):
    _, owner = sample
    mapping = ",".join(f"{m}={k}" for m, k in owner.items())
    out = tmp_path / "C.npz"
    assert run_chain(sample, out, "--methods", "rigid", "--marker-map", mapping) == 0
    np.testing.assert_allclose(read_study(out).chains["rigid"]["thigh"].compose().matrix,
                               rigid_chain.chains["rigid"]["thigh"].compose().matrix, atol=1e-9)


@pytest.mark.parametrize("change, message", [
    (["--segment", "pelvis=RTHI1,RTHI2,RTHI3"], "a knee MRI gives the femur and the tibia"),
    (["--reference", "500"], "expected a frame 0-59"),
    (["--methods", "rigid,magic"], "expected methods among"),
    (["--marker-map", "MRI77=RTHI1,MRI2=RTHI2,MRI3=RTHI3"], "not in markers.csv"),
])
def test_bad_requests_name_what_is_wrong(sample, capsys, tmp_path, change, message):
    assert run_chain(sample, tmp_path / "C.npz", "--methods", "rigid", *change) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "C.npz").exists()


def test_existing_output_is_kept_and_a_folder_without_markers_refused(sample, capsys,
                                                                     tmp_path):
    out = tmp_path / "C.npz"
    out.write_bytes(b"mine")
    assert run_chain(sample, out, "--methods", "rigid") == 2
    assert "--overwrite" in capsys.readouterr().err and out.read_bytes() == b"mine"
    paths, _ = sample
    assert main(["chain", str(paths["trial"]), "--mri", str(tmp_path), *SEGMENTS,
                 "--out", str(tmp_path / "D.npz")]) == 2
    assert "no markers.csv" in capsys.readouterr().err


def test_info_describes_the_chains_file(sample, capsys, tmp_path):
    out = tmp_path / "C.npz"
    assert run_chain(sample, out, "--methods", "rigid") == 0
    capsys.readouterr()
    assert main(["info", str(out), "--json"]) == 0
    import json

    info, = json.loads(capsys.readouterr().out)["files"]
    assert info["kind"] == "chains" and info["segments"] == ["thigh", "shank"]
    assert info["methods"] == ["rigid"] and info["frames"] == 60
    assert info["meshes"]["shank"][0] == "tibia"
    low, high = info["knee_flexion_deg_rigid"]
    assert low < 6.0 < 50.0 < high           # the sample flexes to 60 deg


def test_the_artefact_model_rides_the_chain_in_the_mri_axes(sample, rigid_chain, tmp_path):
    """`--methods model` builds its chain; a model of no artefact gives the rigid chain, and the
    packaged model moves the bones by no more than its slopes allow."""
    from skel.mocap.artefact import ArtefactModel, load_model

    zero = {s: np.zeros(6) for s in ("thigh", "shank")}
    ArtefactModel(zero, zero, zero).save(tmp_path / "zero.json")
    out = tmp_path / "M.npz"
    assert run_chain(sample, out, "--methods", "rigid,model", "--artefact-model",
                     str(tmp_path / "zero.json")) == 0
    study = read_study(out)
    for seg in KNEE_SAMPLE_SEGMENTS:
        np.testing.assert_allclose(study.chains["model"][seg].compose().matrix,
                                   rigid_chain.chains["rigid"][seg].compose().matrix, atol=1e-9)
    assert run_chain(sample, tmp_path / "P.npz", "--methods", "model,global") == 0
    packaged = read_study(tmp_path / "P.npz")
    flexion = packaged.knee["model"]["flexion_deg"]
    change = np.nanmax(np.abs(flexion - flexion[0]))
    for seg in KNEE_SAMPLE_SEGMENTS:
        slope = np.abs(load_model().slope[seg][:3]).sum()     # deg per deg, an upper bound
        R_model = packaged.chains["model"][seg].compose().matrix[:, :3, :3]
        R_rigid = rigid_chain.chains["rigid"][seg].compose().matrix[:, :3, :3]
        moved = Rotation.from_matrix(np.swapaxes(R_rigid, 1, 2) @ R_model).magnitude()
        assert np.degrees(moved).max() <= slope * change + 1e-6
