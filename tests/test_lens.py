"""Lens distortion: the camera model against OpenCV, undoing it in the resampling step into the
canonical camera (exactly, on an analytically rendered scene), the store's manifest fields and
the calibration rules of ROS CameraInfo (K + D for raw topics, P for rectified ones)."""

from __future__ import annotations

import hashlib
import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from core import camera as camera_mod
from core.camera import (
    FILL,
    CameraError,
    Pinhole,
    canonical_frame,
    mirror_intrinsics,
    resample,
    resamples_unchanged,
)
from core.store import ClipDataset, ClipSpec, ClipStore, Manifest, SequenceMeta, StoreWriter
from core.store.clips import sequence_camera
from core.store.codec import encode_image
from core.store.format import FORMAT_NAME
from ingest.calibration import CalibrationResult, camera_from_calibration, is_rectified_topic

PLUMB = (-0.28, 0.07, 1.2e-3, -8e-4, 0.01)
RATIONAL = (-0.25, 0.06, 1e-3, -5e-4, 0.004, 0.03, -0.01, 0.002)
FISHEYE = (0.05, -0.01, 0.002, -0.0005)


def random_image(w, h, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def random_points(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-1, 1, (n, 2)), rng.uniform(1.5, 4.0, n)])


def K_of(cam: Pinhole) -> np.ndarray:
    return np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])


# ----------------------------------------------------------------------------------------------
# The model against OpenCV


@pytest.mark.parametrize(
    "model,coeffs",
    [
        ("plumb_bob", PLUMB),
        ("plumb_bob", PLUMB[:4]),  # ROS's 4-coefficient form: k3 = 0
        ("rational_polynomial", RATIONAL),
    ],
)
def test_distort_and_project_match_cv2_project_points(model, coeffs):
    cam = Pinhole(210.0, 205.0, 83.2, 57.9, 160, 120, model, coeffs)
    pts = random_points()
    D = np.array(cam.coeffs)
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K_of(cam), D)
    np.testing.assert_allclose(cam.project(pts), ref[:, 0], rtol=0, atol=1e-9)
    # distort() is the same map on normalised coordinates (K = identity)
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), np.eye(3), D)
    np.testing.assert_allclose(cam.distort(pts[:, :2] / pts[:, 2:]), ref[:, 0], atol=1e-9)


@pytest.mark.parametrize("coeffs", [FISHEYE, (0.0, 0.0, 0.0, 0.0)])
def test_equidistant_matches_cv2_fisheye(coeffs):
    cam = Pinhole(80.0, 82.0, 79.1, 60.3, 160, 120, "equidistant", coeffs)
    # all-zero k is the ideal fisheye (radius = angle), not a pinhole: it stays distorted
    assert cam.distorted and cam.coeffs == tuple(coeffs)
    pts = random_points(seed=1)
    D = np.array(cam.coeffs)
    ref, _ = cv2.fisheye.projectPoints(pts[None], np.zeros(3), np.zeros(3), K_of(cam), D)
    np.testing.assert_allclose(cam.project(pts), ref[0], rtol=0, atol=1e-9)
    ref, _ = cv2.fisheye.projectPoints(pts[None], np.zeros(3), np.zeros(3), np.eye(3), D)
    np.testing.assert_allclose(cam.distort(pts[:, :2] / pts[:, 2:]), ref[0], atol=1e-9)


@pytest.mark.parametrize(
    "model,coeffs",
    [("plumb_bob", PLUMB), ("rational_polynomial", RATIONAL), ("equidistant", FISHEYE)],
)
def test_undistort_inverts_distort(model, coeffs):
    cam = Pinhole(200.0, 200.0, 80.0, 60.0, 160, 120, model, coeffs)
    xy = np.random.default_rng(2).uniform(-0.6, 0.6, (100, 2))
    np.testing.assert_allclose(cam.undistort(cam.distort(xy)), xy, atol=1e-10)


def test_the_lens_is_normalised_frozen_hashable_and_survives_scaling():
    cam = Pinhole(200.0, 200.0, 80.0, 60.0, 160, 120, " Plumb_Bob ", [-0.2, 0.05, 0.0, 0.0])
    assert cam.distortion == "plumb_bob" and cam.coeffs == (-0.2, 0.05, 0.0, 0.0, 0.0)
    assert all(type(c) is float for c in cam.coeffs) and cam.distorted
    assert cam == Pinhole(200, 200, 80, 60, 160, 120, "plumb_bob", np.array([-0.2, 0.05, 0, 0, 0]))
    assert len({cam, Pinhole(200, 200, 80, 60, 160, 120, "plumb_bob", (-0.2, 0.05, 0, 0))}) == 1
    with pytest.raises(AttributeError):
        cam.coeffs = ()  # type: ignore[misc]
    small = cam.scaled(80, 60)
    assert (small.distortion, small.coeffs) == (cam.distortion, cam.coeffs)
    assert small.fx == 100.0
    assert "plumb_bob lens (k1 -0.2, k2 0.05" in cam.describe()
    assert "lens" not in Pinhole(200.0, 200.0, 80.0, 60.0, 160, 120).describe()
    # the field of view goes through the lens: barrel distortion (k1 < 0) sees wider
    assert cam.hfov_deg > Pinhole(*cam.intrinsics, *cam.size).hfov_deg + 1
    rational = Pinhole(200.0, 200.0, 80.0, 60.0, 160, 120, "rational_polynomial", RATIONAL[:5])
    assert rational.coeffs == RATIONAL[:5] + (0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    "model,coeffs",
    [
        (None, ()),
        ("", [0.0] * 5),
        ("none", ()),
        ("plumb_bob", [0.0] * 5),
        ("PLUMB_BOB", [0.0, -0.0, 0.0, 0.0]),
        ("plumb_bob", []),  # ROS's "no distortion": an empty D
        ("rational_polynomial", [0.0] * 8),
    ],
)
def test_zero_coefficients_are_exactly_the_pinhole(model, coeffs):
    plain = Pinhole(88.0, 81.0, 40.3, 29.9, 97, 53)
    cam = Pinhole(88.0, 81.0, 40.3, 29.9, 97, 53, model, coeffs)
    assert cam == plain and hash(cam) == hash(plain)
    assert cam.distortion is None and cam.coeffs == () and not cam.distorted
    img = random_image(97, 53, seed=1)
    for dst in (plain.scaled(64, 40), Pinhole(60.0, 60.0, 31.5, 19.5, 64, 40)):
        np.testing.assert_array_equal(resample(img, cam, dst), resample(img, plain, dst))
    assert resample(img, cam, plain) is img


@pytest.mark.parametrize(
    "model,coeffs,match",
    [
        (
            "kannala_brandt",
            [0.1, 0, 0, 0],
            "'kannala_brandt' cannot be undone; supported: plumb_bob, rational_polynomial, equidistant",
        ),
        ("fov", [0.9], "'fov' cannot be undone; supported: plumb_bob"),
        ("kannala_brandt", [0, 0, 0, 0], "'kannala_brandt' cannot be undone"),  # zero is no pinhole
        ("plumb_bob", [0.1, 0.2, 0.0], "'plumb_bob' takes 4 to 5 coefficients .* got 3"),
        ("plumb_bob", [0.1] * 8, "'plumb_bob' takes 4 to 5 coefficients"),
        ("rational_polynomial", [0.1] * 9, "'rational_polynomial' takes 5 to 8"),
        ("equidistant", [0.1, 0.0, 0.0], "'equidistant' takes 4 coefficients"),
        ("equidistant", [], "'equidistant' takes 4 coefficients"),
        ("plumb_bob", [0.1, float("nan"), 0, 0, 0], "'plumb_bob': k2 must be finite"),
        ("plumb_bob", [0.1, "x", 0, 0], "'plumb_bob': coefficients must be numbers"),
        (None, [0.1, 0, 0, 0, 0], "without a distortion model"),
    ],
)
def test_an_unknown_model_or_bad_coefficients_is_a_named_error(model, coeffs, match):
    with pytest.raises(CameraError, match=match):
        Pinhole(100.0, 100.0, 50.0, 40.0, 100, 80, model, coeffs)


@pytest.mark.parametrize(
    "model,coeffs",
    [("plumb_bob", PLUMB), ("rational_polynomial", RATIONAL), ("equidistant", FISHEYE)],
)
def test_mirroring_a_lens(model, coeffs):
    """The flipped image of a distorted camera is the mirrored scene through the mirrored
    camera: the radial terms stay, p2 changes sign (the working is in mirror_intrinsics)."""
    cam = Pinhole(200.0, 190.0, 70.0, 55.0, 160, 120, model, coeffs)
    mirrored = mirror_intrinsics(cam)
    assert mirror_intrinsics(mirrored) == cam
    if model != "equidistant":
        assert mirrored.coeffs[3] == -cam.coeffs[3] and mirrored.coeffs[2] == cam.coeffs[2]
    pts = random_points(seed=3)
    flipped = cam.project(pts) * [-1, 1] + [cam.width - 1, 0]
    np.testing.assert_allclose(mirrored.project(pts * [-1, 1, 1]), flipped, atol=1e-9)


# ----------------------------------------------------------------------------------------------
# Undoing the lens in resample


def _pattern(x, y, wavelength):
    """A smooth scene painted on the plane of rays: grey level of normalised (X/Z, Y/Z)."""
    return 127.5 + 100.0 * np.sin(2 * np.pi * x / wavelength) * np.sin(
        2 * np.pi * y / wavelength + 0.7
    )


def _radial_inverse(model, k, rd):
    """Undistorted normalised radius of distorted radius ``rd`` for a purely radial lens, by
    Newton on the model's own formula (independent of core.camera's implementation)."""
    if model == "equidistant":
        th = rd.copy()
        for _ in range(30):
            t2 = th * th
            f = th * (1 + k[0] * t2 + k[1] * t2**2 + k[2] * t2**3 + k[3] * t2**4) - rd
            th -= f / (1 + 3 * k[0] * t2 + 5 * k[1] * t2**2 + 7 * k[2] * t2**3 + 9 * k[3] * t2**4)
        return np.tan(th)
    assert model == "plumb_bob" and not any(k[1:])
    r = rd.copy()
    for _ in range(30):
        r -= (r * (1 + k[0] * r * r) - rd) / (1 + 3 * k[0] * r * r)
    return r


def _render(cam: Pinhole, wavelength: float, s: int = 4) -> np.ndarray:
    """``cam``'s image of :func:`_pattern`, each pixel the mean of s x s sub-pixel rays."""
    off = (np.arange(s) + 0.5) / s - 0.5
    u, v = np.meshgrid(
        (np.arange(cam.width)[:, None] + off).ravel(),
        (np.arange(cam.height)[:, None] + off).ravel(),
    )
    x, y = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
    if cam.distorted:
        rd = np.hypot(x, y)
        r = _radial_inverse(cam.distortion, cam.coeffs, rd)
        scale = np.divide(r, rd, out=np.ones_like(rd), where=rd > 0)
        x, y = x * scale, y * scale
    g = _pattern(x, y, wavelength).reshape(cam.height, s, cam.width, s).mean(axis=(1, 3))
    return np.repeat(g.round().astype(np.uint8)[..., None], 3, axis=2)


@pytest.mark.parametrize(
    "src,dst,wavelength,worst_good,least_naive",
    [
        # barrel plumb_bob k1 = -0.28 (up to 6 px at the corners), shrinking 200 -> 170 px
        (
            Pinhole(200.0, 200.0, 79.5, 59.5, 160, 120, "plumb_bob", (-0.28, 0, 0, 0, 0)),
            Pinhole(170.0, 170.0, 63.5, 47.5, 128, 96),
            0.1,
            2.5,
            12.0,
        ),
        # a 110 deg equidistant fisheye into a 70 deg pinhole, enlarging 80 -> 90 px
        (
            Pinhole(80.0, 80.0, 79.5, 59.5, 160, 120, "equidistant", FISHEYE),
            Pinhole(90.0, 90.0, 63.5, 47.5, 128, 96),
            0.2,
            2.5,
            25.0,
        ),
    ],
)
def test_resampling_undoes_the_lens_exactly(src, dst, wavelength, worst_good, least_naive):
    """One scene rendered through the distorted camera and through the canonical pinhole: the
    distorted frame resampled with its lens matches the pinhole's (measured: 1.75 grey levels
    mean for plumb_bob, 1.72 for the fisheye, against 0.97 / 1.23 for the same resampling
    between two pinholes); resampled as if D = 0 it is off by 17.9 / 37.0."""
    img, expected = _render(src, wavelength), _render(dst, wavelength).astype(int)
    good = np.abs(resample(img, src, dst).astype(int) - expected).mean()
    naive = np.abs(resample(img, Pinhole(*src.intrinsics, *src.size), dst) - expected).mean()
    assert good < worst_good, good
    assert naive > least_naive, naive
    assert naive / good > 5, (good, naive)


def test_the_lens_map_is_computed_once_per_camera_pair_and_shared():
    src = Pinhole(200.0, 200.0, 79.5, 59.5, 160, 120, "plumb_bob", PLUMB)
    dst = Pinhole(150.0, 150.0, 63.5, 47.5, 128, 96)
    camera_mod._lens_map.cache_clear()
    first = resample(random_image(160, 120, 1), src, dst)
    for seed in range(2, 6):
        resample(random_image(160, 120, seed), src, dst)
    info = camera_mod._lens_map.cache_info()
    assert (info.misses, info.hits) == (1, 4)
    np.testing.assert_array_equal(resample(random_image(160, 120, 1), src, dst), first)
    assert not camera_mod._lens_map(src, dst)[0].flags.writeable
    assert not resamples_unchanged(src, src) and not resamples_unchanged(src, dst)


def test_a_distorted_destination_is_refused():
    src = Pinhole(100.0, 100.0, 49.5, 39.5, 100, 80)
    with pytest.raises(CameraError, match="plumb_bob lens"):
        resample(
            random_image(100, 80), src, Pinhole(*src.intrinsics, *src.size, "plumb_bob", PLUMB)
        )


def test_outside_the_lens_footprint_and_beyond_its_fold_is_black():
    """Barrel k1 = -0.28 folds back at undistorted radius 1/sqrt(0.84) = 1.09: a wider pinhole's
    rays beyond it would land inside the source again (showing its centre twice); they are
    FILL, as are those landing outside the source; the rest see the (uniform) source."""
    src = Pinhole(60.0, 60.0, 79.5, 59.5, 160, 120, "plumb_bob", (-0.28, 0, 0, 0, 0))
    dst = Pinhole(40.0, 40.0, 79.5, 59.5, 160, 120)
    out = resample(np.full((120, 160, 3), 200, np.uint8), src, dst)
    x, y = np.meshgrid((np.arange(160) - dst.cx) / dst.fx, (np.arange(120) - dst.cy) / dst.fy)
    r = np.hypot(x, y)
    rd = r * (1 - 0.28 * r * r)
    inside = (np.abs(x * rd / r * 60) <= 79.5) & (np.abs(y * rd / r * 60) <= 59.5)
    assert (out[r > 1.095] == FILL).all()
    assert (out[(r < 1.085) & inside] == 200).all()
    assert (out[(r < 1.085) & ~inside] == FILL).all()
    assert ((r > 1.095) & inside).sum() > 1000  # the fold check is what blacks those out


def test_a_half_size_frame_uses_the_lens_scaled():
    cam = Pinhole(200.0, 200.0, 80.0, 60.0, 160, 120, "plumb_bob", PLUMB)
    dst = Pinhole(70.0, 70.0, 39.5, 29.5, 80, 60)
    half = random_image(80, 60, seed=4)
    got = canonical_frame(half, cam, dst, "frame 3")
    np.testing.assert_array_equal(got, resample(half, cam.scaled(80, 60), dst))


# ----------------------------------------------------------------------------------------------
# The store


def _old_style_manifest_json() -> str:
    """A manifest as written before the lens keys existed, by the store's checksum rule."""
    body = {
        "format": FORMAT_NAME,
        "format_version": 1,
        "created_unix_s": 1.0,
        "sequences": {
            "a": {
                "source": "s", "camera": "/cam", "width": 4, "height": 3,
                "fx": 2.0, "fy": 2.0, "cx": 1.5, "cy": 1.0, "extra": {},
            }
        },
        "shards": [],
    }  # fmt: skip
    body["checksum"] = hashlib.sha256(
        json.dumps(body, sort_keys=True, separators=(",", ":")).encode()
    ).hexdigest()
    return json.dumps(body, indent=1, sort_keys=True) + "\n"


def test_the_manifest_keeps_old_stores_and_round_trips_the_lens():
    old = _old_style_manifest_json()
    m = Manifest.from_json(old)
    meta = m.sequences["a"]
    assert meta.distortion is None and meta.distortion_coeffs is None
    # an undistorted manifest is written exactly as before: no new keys, the same bytes
    assert m.to_json() == old
    assert "distortion" not in old
    lens = SequenceMeta(
        "s", "/cam", 4, 3, 2.0, 2.0, 1.5, 1.0, {}, "plumb_bob", [-0.2, 0.1, 0, 0, 0]
    )
    m2 = Manifest(sequences={"a": lens, "b": SequenceMeta(source="x")}, format_version=1)
    text = m2.to_json()
    back = Manifest.from_json(text)
    assert back.sequences == m2.sequences
    entries = json.loads(text)["sequences"]
    assert entries["a"]["distortion"] == "plumb_bob" and "distortion" not in entries["b"]


def _lens_store(root, distortion, coeffs):
    cam = Pinhole(40.0, 40.0, 15.5, 11.5, 32, 24)
    with StoreWriter(root, frames_per_shard=8) as w:
        meta = SequenceMeta(
            "synthetic", "/cam/image_raw", 32, 24, *cam.intrinsics, {}, distortion, coeffs
        )
        w.begin_sequence("seq", meta)
        for k in range(4):
            img = random_image(32, 24, seed=k)
            w.add_frame(k, k * 100_000_000, encode_image(img, "png"), "png", 32, 24, np.eye(4))
    return ClipStore.open(root)


def test_a_store_sequence_carries_its_lens_into_training_frames(tmp_path):
    store = _lens_store(tmp_path / "s", "plumb_bob", [-0.2, 0.05, 0.0, 0.0])
    cam = sequence_camera(store, "seq")
    assert cam.distortion == "plumb_bob" and cam.coeffs == (-0.2, 0.05, 0.0, 0.0, 0.0)
    dst = Pinhole(36.0, 36.0, 15.5, 11.5, 32, 24)
    ds = ClipDataset(store, spec=ClipSpec(clip_length=2, camera=dst))
    frames = ds.clip("seq", 0)["frames"].numpy()
    np.testing.assert_array_equal(frames[0], resample(store.image("seq", 0), cam, dst))


def test_an_unknown_lens_in_a_store_names_store_sequence_and_model(tmp_path):
    store = _lens_store(tmp_path / "s", "fov", [0.9])
    with pytest.raises(CameraError, match=r"sequence seq: camera distortion model 'fov' cannot"):
        sequence_camera(store, "seq")
    with pytest.raises(CameraError, match=str(store.uri).replace("\\", "\\\\")):
        sequence_camera(store, "seq")


# ----------------------------------------------------------------------------------------------
# CameraInfo -> calibration

_K = [500.0, 0.0, 320.5, 0.0, 505.0, 240.25, 0.0, 0.0, 1.0]
_P = [480.0, 0.0, 316.0, 0.0, 0.0, 482.0, 238.0, 0.0, 0.0, 0.0, 1.0, 0.0]
_D = [-0.3, 0.1, 0.001, -0.002, 0.0]
_R = [0.9998, -0.02, 0.0, 0.02, 0.9998, 0.0, 0.0, 0.0, 1.0]  # a stereo rectification rotation


def _info(upper=False, k=_K, d=_D, r=_R, p=_P, model="plumb_bob", width=640, height=480):
    fields = {"k": k, "d": d, "r": r, "p": p}
    if upper:
        fields = {name.upper(): np.asarray(v, dtype=np.float64) for name, v in fields.items()}
    return SimpleNamespace(**fields, distortion_model=model, width=width, height=height)


def test_a_raw_topic_gets_k_and_d_ignoring_r():
    got = camera_from_calibration(_info(), "/camera/image_raw")
    assert got == CalibrationResult(
        (500.0, 505.0, 320.5, 240.25), (640, 480), "plumb_bob", tuple(_D), "K"
    )
    cam = Pinhole(*got.intrinsics, *got.size, got.distortion, got.coeffs)
    assert cam.distorted and cam.coeffs == tuple(_D)


@pytest.mark.parametrize(
    "topic",
    [
        "/camera/image_rect",
        "/camera/image_rect_color",
        "/camera/image_rect/compressed",
        "/stereo/left/rect/image",
    ],
)
def test_a_rectified_topic_gets_p_and_no_distortion(topic):
    got = camera_from_calibration(_info(), topic)
    assert got == CalibrationResult((480.0, 482.0, 316.0, 238.0), (640, 480), None, (), "P")


def test_ros1_uppercase_numpy_fields():
    """rosbags' ROS 1 CameraInfo (and foxglove.CameraCalibration) spell the matrices K D R P."""
    got = camera_from_calibration(_info(upper=True), "/usb_cam/image_raw/compressed")
    assert got.intrinsics == (500.0, 505.0, 320.5, 240.25) and got.coeffs == tuple(_D)
    assert all(type(v) is float for v in got.intrinsics + got.coeffs)
    assert camera_from_calibration(_info(upper=True), "/usb_cam/image_rect").intrinsics[0] == 480.0


def test_an_uncalibrated_camera_info_has_no_intrinsics():
    got = camera_from_calibration(
        _info(k=[0.0] * 9, d=[], p=[0.0] * 12, width=0, height=0), "/cam/image"
    )
    assert got.intrinsics is None and got.size is None and got.from_matrix == "K"
    assert (
        camera_from_calibration(_info(k=[0.0] * 9, p=[0.0] * 12), "/cam/image_rect").intrinsics
        is None
    )
    # a rectified topic without P whose raw image has no lens and no rotation: K is the same image
    got = camera_from_calibration(
        _info(d=[0.0] * 5, r=np.eye(3).ravel(), p=[0.0] * 12), "/cam/image_rect"
    )
    assert (got.intrinsics, got.from_matrix) == ((500.0, 505.0, 320.5, 240.25), "K")


def test_an_unknown_model_is_returned_and_refused_by_the_camera():
    got = camera_from_calibration(_info(model="kannala_brandt", d=[0.1, 0, 0, 0]), "/cam/image_raw")
    assert got.distortion == "kannala_brandt"
    with pytest.raises(CameraError, match="'kannala_brandt' cannot be undone"):
        Pinhole(*got.intrinsics, *got.size, got.distortion, got.coeffs)


def test_rectified_topic_names():
    assert is_rectified_topic("/cam/image_rect_mono") and is_rectified_topic("rect")
    for raw in (
        "/cam/image_raw",
        "/cam/image",
        "/cam/image_color",
        "/direct/image",
        "/rectangle/image_raw",
    ):
        assert not is_rectified_topic(raw), raw
