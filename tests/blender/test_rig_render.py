"""skel_addon.rig_render: the calibrated rig scene rendered by Blender lands where the cameras
say it does; skel_addon.units.blender_camera: core's OpenCV cameras in Blender's terms."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

BOARD_IMAGES = 10
FRAMES = 4


@pytest.fixture(scope="module")
def rig():
    from skel.synth.cameras import BoardSpec
    from skel.synth.rig_video import rig_scene, studio_rig

    return rig_scene(studio_rig(2, seed=3, spread_deg=40.0), frames=FRAMES, reliable=10, edge=10,
                     board=BoardSpec(9, 6, 30.0), board_images=BOARD_IMAGES, seed=3)


@pytest.fixture(scope="module")
def rendered(bpy, addon, rig, tmp_path_factory):
    rig_render = importlib.import_module(f"{addon.__name__}.skel_addon.rig_render")
    scene = rig_render.build(rig)
    out = tmp_path_factory.mktemp("rig")
    done = []
    folders = rig_render.render(scene, out, n_board=BOARD_IMAGES, n_frames=FRAMES,
                                progress=lambda d, n: done.append((d, n)))
    assert done[-1] == (4, 4)
    return folders


def test_board_corners_land_on_the_true_projections(rig, rendered):
    """The camera conversion (`skel_addon.units.blender_camera`): detected corners within
    0.25 px of the projections, half-pixel convention included (a half-pixel slip is 0.7 px
    RMS)."""
    import cv2

    from skel.cameras.calibrate import detect, parse_board

    board = parse_board("checkerboard:9x6:30")
    errors = []
    for c, folder in enumerate(rendered["board"]):
        files = sorted(folder.glob("*.png"))
        assert len(files) == BOARD_IMAGES
        for i, path in enumerate(files):
            found = detect(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), board)
            if found is None:
                continue
            uv, ids = found
            corners = board.object_points()[ids]
            lab = corners @ rig.T_lab_board[i, :3, :3].T + rig.T_lab_board[i, :3, 3]
            errors.append(uv - rig.cameras[c].project(lab))
    errors = np.concatenate(errors)
    assert len(errors) >= 54 * BOARD_IMAGES, "the board was found in fewer than half the images"
    assert np.sqrt(np.mean(np.sum(errors ** 2, axis=1))) < 0.25


def test_calibration_from_the_rendered_boards_finds_the_cameras(rig, rendered):
    from skel.geometry import rotation_angle_deg
    from skel.pipeline.cameras import calibrate_sources

    cal = calibrate_sources(rendered["board"], "checkerboard:9x6:30", origin_frame=0)
    assert cal.rms_px < 0.3
    for truth, found in zip(rig.cameras, cal.cameras):
        # the board is 300 mm across at about 1 m: 0.25 px of corner noise over ~500 corners
        # puts a camera within a few mm and a few tenths of a degree
        assert np.linalg.norm(truth.center - found.center) < 5.0
        assert rotation_angle_deg(truth.R, found.R) < 0.3


def test_shoe_mesh_is_the_scene_at_every_frame(bpy, addon, rig):
    """Shape keys and keyed pose reproduce ``T_lab_object[f] @ (coeffs[f] @ fields)``."""
    rig_render = importlib.import_module(f"{addon.__name__}.skel_addon.rig_render")
    scene = rig_render.build(rig)
    shoe = scene.objects["shoe"]
    for f in range(FRAMES):
        scene.frame_set(1 + f)
        depsgraph = scene.view_layers[0].depsgraph     # this scene's, not the window's
        depsgraph.update()
        evaluated = shoe.evaluated_get(depsgraph)
        mesh = evaluated.to_mesh()
        co = np.empty(3 * len(mesh.vertices), np.float32)
        mesh.vertices.foreach_get("co", co)
        evaluated.to_mesh_clear()
        M = np.array(evaluated.matrix_world)
        world = co.reshape(-1, 3).astype(float) @ M[:3, :3].T + M[:3, 3]
        T = rig.T_lab_object[f]
        truth = (rig.coeffs[f] @ rig.fields.reshape(len(rig.fields), -1)).reshape(-1, 3)
        truth = (truth @ T[:3, :3].T + T[:3, 3]) / 1000.0
        # float32 vertices of a shoe ~0.5 m from the origin: ~1e-7 m
        np.testing.assert_allclose(world, truth, atol=2e-6)


def test_every_tracked_feature_is_on_the_rendered_shoe(rig, rendered):
    import cv2

    for c, folder in enumerate(rendered["shoe"]):
        files = sorted(folder.glob("*.png"))
        assert len(files) == FRAMES
        image = cv2.imread(str(files[0]), cv2.IMREAD_GRAYSCALE)
        background = np.median(np.r_[image[0], image[-1]])     # the world colour at the edges
        index, uv0, _ = rig.features(c)
        x, y = np.rint(uv0).astype(int).T
        # the background is one flat grey; somewhere in a feature's 3 x 3 pixels is the shoe
        near = np.stack([image[y + dy, x + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
        assert np.all(np.any(near != background, axis=0))
        # and a frame differs from the next: the shoe moves
        assert np.abs(cv2.imread(str(files[1]), 0).astype(float) - image).mean() > 0.5


def test_blender_camera_projects_as_the_opencv_camera(addon):
    """Blender's pinhole (look down -Z, +Y up, shift in units of the width, image from the
    corner) lands every point where `Camera.project` does (pixel centres at integers)."""
    from skel.synth.rig_video import studio_rig

    blender_camera = importlib.import_module(f"{addon.__name__}.skel_addon.units").blender_camera
    rng = np.random.default_rng(4)
    for cam in studio_rig(3, seed=2):
        view = blender_camera(cam)
        assert view["name"] == cam.name
        W, H = cam.size
        X = rng.uniform(-150, 150, (50, 3)) + [0, 0, 120]
        p = (np.linalg.inv(view["matrix_world"]) @ np.c_[X / 1000, np.ones(50)].T).T
        scale = view["lens_mm"] / view["sensor_width_mm"] * W
        u = W / 2 - view["shift_x"] * W + scale * p[:, 0] / -p[:, 2] - 0.5
        v = H / 2 + view["shift_y"] * W - scale * p[:, 1] / -p[:, 2] - 0.5
        np.testing.assert_allclose(np.c_[u, v], cam.project(X), atol=1e-8)


def test_blender_camera_refuses_what_blender_cannot_render(addon):
    from skel.synth.cameras import rig

    blender_camera = importlib.import_module(f"{addon.__name__}.skel_addon.units").blender_camera
    SkelError = importlib.import_module(f"{addon.__name__}.core.errors").SkelError
    with pytest.raises(SkelError, match="no distortion"):
        blender_camera(rig(1, seed=0)[0])            # with lens distortion


def test_cycles_renders_the_face_shaded_and_noisy(bpy, addon, tmp_path):
    """The lit engine (`build(engine="cycles")`) with no board: a few tiny frames of the face,
    lit (a range of greys on the face, not the flat world grey), where the truth puts it, and
    with noise that changes from frame to frame (the seed is animated)."""
    import cv2

    from skel.synth.rig_video import object_scene

    rig_render = importlib.import_module(f"{addon.__name__}.skel_addon.rig_render")
    face = object_scene("face", frames=3, motion_frames=3, reliable=4, edge=4, seed=1)
    scene = rig_render.build(face, engine="cycles", samples=2)
    assert scene.render.engine == 'CYCLES' and scene.cycles.use_animated_seed
    assert any(o.type == 'LIGHT' for o in scene.objects) and "board" not in scene.objects
    scene.render.resolution_percentage = 25                        # 160 x 120
    with pytest.raises(ValueError, match="passes"):
        rig_render.render(scene, tmp_path, passes=("board", "face"), n_board=0, n_frames=2)
    folders = rig_render.render(scene, tmp_path, passes=("face",), n_board=0, n_frames=2)
    files = sorted(folders["face"][0].glob("*.png"))
    assert len(files) == 2
    first, second = (cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files)
    assert first.shape == (120, 160)
    background = np.median(np.r_[first[0], first[-1]])
    x, y = np.rint((face.uv[0, 0] + 0.5) / 4 - 0.5).astype(int).T
    near = np.stack([first[y + dy, x + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
    assert np.all(np.any(near != background, axis=0))             # the face is there
    lit = first[np.abs(first.astype(float) - background) > 3]
    assert lit.size > 0.1 * first.size and np.ptp(lit) > 60       # shading, not one grey
    assert np.abs(second.astype(float) - first).mean() > 0.5


def test_build_refuses_an_unknown_engine(bpy, addon):
    from skel.synth.rig_video import object_scene

    rig_render = importlib.import_module(f"{addon.__name__}.skel_addon.rig_render")
    with pytest.raises(ValueError, match="engine"):
        rig_render.build(object_scene("face", frames=2, reliable=2, edge=2), engine="povray")
