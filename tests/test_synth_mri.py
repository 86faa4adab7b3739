"""The knee MRI generators of skel.synth.mri: protocol phantom and DESS from labels."""

import numpy as np
import pytest
from scipy import ndimage as ndi

from skel.errors import SkelError
from skel.io import read_volume
from skel.synth.mri import (DESS_WE, KneePhantom, dess_from_labels, knee_phantom)
from skel.types import Volume


@pytest.fixture(scope="module")
def subject():
    return knee_phantom(seed=0)


@pytest.fixture(scope="module")
def template():
    return knee_phantom(seed=0, variant="template")


def test_phantom_has_the_papers_protocol_grid(subject):
    assert isinstance(subject, KneePhantom)
    vol, lab = subject.volume, subject.labels
    assert vol.shape == lab.shape == (256, 160, 128)
    assert vol.data.dtype == np.float32 and lab.data.dtype == np.uint8
    np.testing.assert_array_equal(vol.affine, lab.affine)
    # 256 x 160 in-plane over 160 x 120 mm, 128 slices of 1.3 mm
    np.testing.assert_allclose(vol.spacing, [0.625, 0.75, 1.3])
    # sagittal: i superior (readout), j anterior, k right; field of view centred on the origin
    np.testing.assert_allclose(vol.affine[:3, :3], [[0, 0, 1.3], [0, 0.75, 0], [0.625, 0, 0]])
    np.testing.assert_allclose(vol.world((np.array(vol.shape) - 1) / 2), 0, atol=1e-9)
    half = knee_phantom(scale=0.5)
    assert half.volume.shape == (128, 80, 64)
    np.testing.assert_allclose(half.volume.spacing, [1.25, 1.5, 2.6])


def test_labels_and_markers_are_all_present(subject):
    counts = np.bincount(subject.labels.data.ravel(), minlength=7)
    assert counts.size == 7 and (counts > 0).all()
    assert subject.markers_mm.shape == (8, 3)
    # every marker sphere (8 mm on a 1 mm housing) lies inside the field of view
    lo, hi = subject.volume.world([0, 0, 0]), subject.volume.world(np.array(
        subject.volume.shape) - 1)
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    assert ((subject.markers_mm - 5 > lo) & (subject.markers_mm + 5 < hi)).all()
    # markers are the brightest objects: the image at each centre exceeds every cartilage voxel
    ijk = np.rint(np.linalg.solve(subject.volume.affine, np.c_[subject.markers_mm,
                                                              np.ones(8)].T)[:3].T).astype(int)
    peak = subject.volume.data[tuple(ijk.T)]
    cart = subject.volume.data[subject.labels.data == 2]
    assert peak.min() > np.percentile(cart, 99)


@pytest.mark.parametrize("variant", ["subject", "template"])
def test_cartilage_thickness_by_distance_transform(variant, subject, template):
    ph = subject if variant == "subject" else template
    lab, spacing = ph.labels.data, ph.labels.spacing
    for cartilage, bone in ((2, 1), (4, 3), (6, 5)):
        nominal = ph.thickness_mm[cartilage]
        assert 1.5 <= nominal <= 3.0
        near = np.argwhere(lab == cartilage)
        box = tuple(slice(max(a - 8, 0), b + 9) for a, b in zip(near.min(0), near.max(0)))
        sub = lab[box]
        to_bone = ndi.distance_transform_edt(sub != bone, sampling=spacing)[sub == cartilage]
        # the distance to the nearest bone voxel centre exceeds the distance to the bone surface
        # by up to one voxel along the normal, on average half of the largest spacing
        assert abs(np.percentile(to_bone, 95) - nominal) <= spacing.max() / 2


def test_air_noise_is_rayleigh():
    ph = knee_phantom(scale=0.5, snr=10.0, seed=5)
    sigma = 1.0 / 10.0
    x = ph.volume.world(np.indices(ph.volume.shape).reshape(3, -1).T)[:, 0]
    air = ph.volume.data.ravel()[np.abs(x) > 70.0]  # beyond the skin (52-56 mm) and markers
    assert air.size > 50_000
    # magnitude of zero-mean complex Gaussian noise: E m^2 = 2 sigma^2, mean = sigma sqrt(pi/2);
    # relative standard errors with > 5e4 samples are < 1 %, tolerance 3 %
    assert np.mean(air.astype(float) ** 2) == pytest.approx(2 * sigma**2, rel=0.03)
    assert air.mean() == pytest.approx(sigma * np.sqrt(np.pi / 2), rel=0.03)
    assert air.min() >= 0


def test_phantom_is_deterministic_from_the_seed():
    a, b, c = (knee_phantom(scale=0.3, seed=s) for s in (7, 7, 8))
    np.testing.assert_array_equal(a.volume.data, b.volume.data)
    np.testing.assert_array_equal(a.markers_mm, b.markers_mm)
    assert not np.array_equal(a.volume.data, c.volume.data)
    assert np.abs(a.markers_mm - c.markers_mm).max() > 0.5


def test_template_is_another_shape(subject, template):
    s, t = subject.labels.data, template.labels.data
    for code in (1, 3, 5):
        dice = 2 * np.sum((s == code) & (t == code)) / (np.sum(s == code) + np.sum(t == code))
        assert dice < 0.9
    assert all(abs(template.thickness_mm[c] - subject.thickness_mm[c]) > 0.1 for c in (2, 4, 6))
    assert not np.allclose(subject.params["T_world_knee"], template.params["T_world_knee"])


def test_phantom_rejects_bad_options():
    with pytest.raises(SkelError, match="variant"):
        knee_phantom(variant="cadaver")
    with pytest.raises(SkelError, match="scale"):
        knee_phantom(scale=0.0)
    with pytest.raises(SkelError, match="markers"):
        knee_phantom(scale=0.3, markers=40)
    with pytest.raises(SkelError, match="snr"):
        knee_phantom(scale=0.3, snr=-1.0)


@pytest.fixture(scope="module")
def oai_crop(data_dir):
    """A 40 x 120 x 120 crop of a real OAI label map around the joint, with its own affine."""
    full = read_volume(data_dir / "knee_labels_oai" / "9014797_00m_labels.nii.gz")
    centre = np.argwhere(np.isin(full.data, (2, 4))).mean(axis=0).astype(int)
    lo = centre - [20, 60, 60]
    box = tuple(slice(a, a + n) for a, n in zip(lo, (40, 120, 120)))
    affine = full.affine.copy()
    affine[:3, 3] = full.world(lo)
    return Volume(np.asarray(full.data[box]), affine)


def test_dess_keeps_the_grid_and_orders_tissues(oai_crop):
    out = dess_from_labels(oai_crop, seed=1)
    assert out.shape == oai_crop.shape and out.data.dtype == np.float32
    np.testing.assert_array_equal(out.affine, oai_crop.affine)
    lab, img = oai_crop.data, out.data
    med = {c: np.median(img[lab == c]) for c in range(7) if (lab == c).any()}
    bone = np.isin(lab, (1, 3, 5))
    core = ndi.binary_erosion(bone, iterations=6, border_value=1)
    rim = bone & ~ndi.binary_erosion(bone, border_value=1)   # the outermost bone voxels
    # cartilage bright > marrow intermediate > cortical rim dark; background below cartilage
    present = [c for c in (2, 4, 6) if np.sum(lab == c) > 100]
    assert {2, 4} <= set(present)
    for cart in present:
        assert med[cart] > 1.5 * np.median(img[core])
    assert np.median(img[rim]) < 0.5 * np.median(img[core])
    assert med[0] < med[2]


def test_dess_tissue_signal_without_noise(oai_crop):
    clean = dess_from_labels(oai_crop, snr=np.inf, bias=0.0, psf_mm=0.0).data
    lab = oai_crop.data
    np.testing.assert_allclose(clean[np.isin(lab, (2, 4, 6))], DESS_WE["cartilage"], rtol=1e-6)
    fluid = np.isclose(clean, DESS_WE["fluid"])
    assert fluid.sum() > 100 and (lab[fluid] == 0).all()       # a film, on background only
    assert (clean[np.isin(lab, (1, 3, 5))] <= DESS_WE["marrow"] + 1e-6).all()
    soft = clean[(lab == 0) & ~fluid]
    assert soft.std() > 0.1 * soft.mean()                      # not uniform
    assert DESS_WE["fat"] - 1e-6 <= soft.min() and soft.max() <= DESS_WE["muscle"] + 1e-6


def test_dess_noise_and_bias_follow_the_options(oai_crop):
    a = dess_from_labels(oai_crop, seed=2)
    b = dess_from_labels(oai_crop, seed=2)
    np.testing.assert_array_equal(a.data, b.data)
    # with no bias and no blur, cartilage = |0.7 + noise|: near-Gaussian with sigma 0.7 / snr
    flat = dess_from_labels(oai_crop, snr=20.0, bias=0.0, psf_mm=0.0).data
    core = ndi.binary_erosion(oai_crop.data == 2, iterations=1)
    assert flat[core].std() == pytest.approx(0.7 / 20.0, rel=0.1)


def test_dess_rejects_what_is_not_a_label_map():
    with pytest.raises(SkelError, match="labels"):
        dess_from_labels(np.zeros((4, 4, 4)))
    with pytest.raises(SkelError, match="0-6"):
        dess_from_labels(Volume(np.full((4, 4, 4), 9, np.uint8), np.eye(4)))
    with pytest.raises(SkelError, match="integer"):
        dess_from_labels(Volume(np.full((4, 4, 4), 1.5), np.eye(4)))
