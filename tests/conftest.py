"""Shared fixtures: where the real data of ../shared/data lives."""

from __future__ import annotations

import os
from pathlib import Path

# Under pytest-xdist (`make test`: two processes on two cores) each process keeps the numerical
# libraries to one thread, so that two processes do not run four threads on two cores. Set
# before numpy is imported (nothing imports it before this file).
if os.environ.get("PYTEST_XDIST_WORKER"):
    for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                  "ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS"):
        os.environ.setdefault(_name, "1")

import pytest

ROOT = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    """``SKEL_DATA`` if set, else ``../shared/data`` beside the checkout."""
    return Path(os.environ.get("SKEL_DATA", ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The real data folder. Missing data fails in CI (CI=true) and skips, saying so, elsewhere."""
    root = data_root()
    if not (root / "README.md").is_file():
        message = f"real data not found at {root}: set SKEL_DATA to the shared data folder"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return root


# -- the fast loop --------------------------------------------------------------------------------
#
# `make test-fast` runs `pytest -m "not slow and not blender"`; `make test` and CI run everything.
# The tests below are marked `slow` here rather than in their files. Each entry is a node id, or
# a node id without its parameters (then every parameter set is slow), with the time it took:
# `pytest --durations=0` of the suite without tests/blender on 2 shared cores (load ~10, so about
# 2.5 times the time on an idle machine). Where a module-scoped fixture is expensive, every test
# using it is listed, or the fixture's cost would only move to the next test. A test that is a
# module's only fast check of its main function is kept even at a few seconds: no module is left
# without a fast test, though `segment_knee` (pipeline/mri.py) and `calibrate_rig` (cameras/
# calibrate.py) run only in the full suite.
SLOW = {
    # skel batch: a Dask LocalCluster started, and a manifest with chains and an NRSfM fit
    "tests/test_batch.py::test_on_a_dask_cluster_the_results_are_those_of_the_local_run": 3,
    "tests/test_batch.py::test_a_manifest_runs_correct_chain_and_nrsfm_with_per_trial_options":
        5,
    "tests/test_mri_register.py::test_library_registration_segments_the_phantom": 46,
    # the study's sections and the demo chain: several fits per K and per scene
    "tests/test_study_video.py::test_k_curves_on_the_standard_sequences_sits_beside_dai": 173,
    "tests/test_study_video.py::test_k_curves_without_the_data_says_so_and_still_draws_the_scenes":
        25,
    "tests/test_study_video.py::test_video_to_shapes_runs_the_chain_and_draws_figure_4": 115,
    "tests/test_study_video.py::test_table4_has_the_papers_column_and_the_truth_k_beats_rigid": 25,
    "tests/test_study_markers.py::test_table3_section_has_the_papers_column_and_a_figure": 12,
    "tests/test_study_markers.py::test_knee_angles_section": 8,
    "tests/test_study_markers.py::test_sta_pins_on_two_small_real_trials": 6,
    # the MRI stage end to end: the module fixture `result` (segment_knee) takes 80 s
    "tests/test_mri_pipeline.py::test_cli_writes_the_folder_and_refuses_bad_input": 101,
    "tests/test_mri_pipeline.py::test_bones_cartilage_and_markers_of_the_phantom": 80,
    "tests/test_mri_pipeline.py::test_outputs_are_complete_and_never_half_written": 80,
    "tests/test_mri_pipeline.py::test_the_report_section_scores_the_written_outputs": 85,
    "tests/test_mri_affine.py::test_the_mirror_image_of_the_other_side_fits_better": 20,
    # choosing K: a fit for every candidate K
    "tests/test_nrsfm_select.py::test_the_true_number_of_basis_shapes_is_chosen": 117,
    "tests/test_nrsfm_cli.py::test_auto_basis_writes_the_curve_that_chose_k": 36,
    "tests/test_nrsfm_cli.py::test_the_default_auto_basis_chooses_the_true_k": 60,
    "tests/test_nrsfm_bregler.py::test_the_table_2_trend_on_the_synthetic_torso": 37,
    "tests/test_nrsfm_homogeneous.py::test_residual_decreases_up_to_k5_as_in_table_3": 27,
    # large inputs
    "tests/test_io_markers.py::test_large_trajectories_round_trip_through_c3d_and_trc": 38,
    "tests/test_nrsfm_bmm.py::test_real_drink_sequence": 15,
    "tests/test_nrsfm_homogeneous.py::test_1000_frames_16_markers_k3_with_gaps_converge_to_the_noise_level":
        6,
    "tests/test_atomic.py::test_a_run_killed_while_writing_leaves_the_old_output": 21,
    # rig calibration on rendered boards: the module fixture `rendered` takes 20 s
    "tests/test_cameras_calibrate.py::test_detected_corners_lie_on_the_true_projections": 20,
    "tests/test_cameras_calibrate.py::test_rig_is_recovered_in_the_floor_board_frame": 29,
    "tests/test_cameras_calibrate.py::test_a_camera_that_never_sees_the_board_is_a_clear_error": 20,
    "tests/test_cameras_cli.py::test_triangulate_with_basis_writes_lab_shapes": 16,
    "tests/test_cameras_cli.py::test_calibrate_image_folders_writes_a_rig_in_the_board_frame": 15,
    # a few seconds each, with faster tests of the same functions beside them
    "tests/test_nrsfm_bmm.py::test_missing_entries[3]": 8,
    "tests/test_nrsfm_bmm.py::test_two_cameras": 5,
    "tests/test_nrsfm_bmm.py::test_exact_recovery_without_noise[2]": 4,
    "tests/test_nrsfm_bmm.py::test_auto_candidates_stop_at_the_determined_k": 3,
    "tests/test_nrsfm_bregler.py::test_two_cameras_beat_one_under_noise": 6,
    "tests/test_nrsfm_bregler.py::test_noise_free_shapes_are_recovered_exactly[2-2]": 3,
    "tests/test_nrsfm_bregler.py::test_the_shapes_follow_the_linear_model": 3,
    "tests/test_nrsfm_homogeneous.py::test_k3_noise_residual_monotone_and_at_noise_level": 4,
    "tests/test_nrsfm_homogeneous.py::test_missing_markers_are_reconstructed[3]": 3,
    "tests/test_track_rank.py::test_occluded_frames_of_an_edge_feature_are_filled_from_the_low_rank_model":
        6,
    "tests/test_track_rank.py::test_choose_rank_stops_the_sweep_with_the_rank_of_the_full_sweep": 6,
    "tests/test_track_lk.py::test_forward_backward_check_marks_an_occluded_feature_lost": 6,
    "tests/test_mocap_interval.py::test_default_reference_is_the_first_frame_that_sees_all_markers":
        6,
    "tests/test_bad_input.py::test_bad_input_is_one_line_exit_2_naming_the_source[video_truncated]":
        5,
    "tests/test_cli.py::test_info_on_the_dicom_folder": 3,
    "tests/test_track_lk.py::test_plain_pyramidal_lk_drifts_along_a_1d_texture": 4,
    "tests/test_track_synth.py::test_video_truth_and_textures_sit_at_the_features": 4,
    "tests/test_nrsfm_bregler.py::test_pixel_units_only_scale_the_shapes": 3,
    "tests/test_nrsfm_bregler.py::test_rotations_are_scaled_orthographic_and_the_rig_is_fixed": 2,
    "tests/test_nrsfm_homogeneous.py::test_every_pose_is_proper_rigid[3]": 2,
    "tests/test_nrsfm_homogeneous.py::test_every_pose_is_proper_rigid[4]": 3,
    "tests/test_nrsfm_homogeneous.py::test_every_pose_is_proper_rigid[5]": 2,
    "tests/test_nrsfm_bmm.py::test_exact_recovery_without_noise[3]": 2,
    "tests/test_synth_rig_video.py::test_slower_motion_is_the_start_of_the_same_motion": 3,
    "tests/test_mri_rigid.py::test_a_to_b_is_the_inverse_of_b_to_a": 2,
    "tests/test_mocap_interval.py::test_reference_frame_estimate_is_the_reference_cluster_frame[harmonic]":
        3,
    "tests/test_mocap_interval.py::test_reference_frame_estimate_is_the_reference_cluster_frame[flexion]":
        2,
    "tests/test_mocap_interval.py::test_orientation_sd_matches_the_actual_error_when_the_form_fits":
        5,
    "tests/test_mocap_interval.py::test_the_generators_own_artefact_modes_recover_the_bone_exactly[0.4]":
        3,
    "tests/test_mocap_interval.py::test_time_defaults_to_frame_numbers_and_period_to_the_trial": 2,
}
# Kept in the fast loop although they take 5-10 s (load ~10), as their module's only fast test of
# its main function: test_mri_affine.py::test_recovers_a_known_affine_within_a_fraction_of_a_voxel
# (register_affine), test_nrsfm_select.py::test_progress_is_reported_per_fit (choose_k),
# test_study_video.py::test_table2_has_the_papers_column_and_the_non_rigid_model_beats_rigid.


def _process_group(item) -> str | None:
    """The xdist group of a test (see `pytest_collection_modifyitems`), or None."""
    if "bpy" in item.fixturenames:
        return "blender"
    for defs in item._fixtureinfo.name2fixturedefs.values():
        fixture = defs[-1]
        shared = fixture.scope in ("module", "package", "session")
        # data_dir is a path; conftest fixtures of the Blender suite are its own group
        if shared and fixture.argname != "data_dir" and fixture.baseid:   # data_dir: a path
            return item.nodeid.split("::")[0]
    return None


@pytest.hookimpl(tryfirst=True)     # before pytest-xdist adds the group to the node ids
def pytest_collection_modifyitems(config, items):
    """Mark the tests of `SLOW`; warn about an entry of a collected file that matches no test
    (a test renamed or removed: its entry would silently stop keeping the loop fast).

    For `make test`'s two processes (pytest-xdist, ``--dist loadgroup``), `xdist_group` says
    which tests share a process: every test with Blender in-process (the `bpy` fixture), so the
    extension is built and installed once; the tests of a file with module or session fixtures
    of its own, so those are built once; every other test goes where a process is free."""
    matched = set()
    files = set()
    for item in items:
        nodeid = item.nodeid
        files.add(nodeid.split("::")[0])
        group = _process_group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
        key = nodeid if nodeid in SLOW else nodeid.split("[")[0]
        if key in SLOW:
            matched.add(key)
            item.add_marker(pytest.mark.slow(reason=f"takes {SLOW[key]} s"))
    if any("::" in arg for arg in config.args):     # single tests asked for by node id
        return
    stale = [key for key in SLOW if key.split("::")[0] in files and key not in matched]
    for key in stale:
        config.issue_config_time_warning(
            pytest.PytestConfigWarning(f"tests/conftest.py SLOW names no collected test: {key}"),
            stacklevel=2)
