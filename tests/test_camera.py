import math
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.camera import Camera

TABLE_I = dict(f=0.0048, ku=1 / 4.65e-6, kv=1 / 4.65e-6, u0=512, v0=384, width=1024, height=768)


def check_camera(skew: float = math.pi / 2) -> Camera:
    """docs/paper.md check value camera: f = 8 mm, 10 µm pixels, principal point (500, 500)."""
    return Camera(0.008, 1e5, 1e5, 500, 500, 1000, 1000, skew=skew)


def test_interaction_matrix_reference_value() -> None:
    L = check_camera().interaction_matrix([[200.0, 300.0]], [2.0])
    expected = [[-400, 0, -150, 75, -912.5, -200], [0, -400, -100, 850, -75, 300]]
    np.testing.assert_allclose(L, expected, rtol=0, atol=1e-12)


def test_matrix_is_eq1() -> None:
    beta = math.radians(80.0)
    cam = Camera(0.008, 1e5, 1.2e5, 480, 510, 1000, 1000, skew=beta)
    f, ku, kv = 0.008, 1e5, 1.2e5
    expected = [[f * ku, -f * ku / math.tan(beta), 480], [0, f * kv / math.sin(beta), 510], [0, 0, 1]]
    np.testing.assert_allclose(cam.matrix, expected)
    assert cam.fx == pytest.approx(f * ku)
    assert cam.fy == pytest.approx(f * kv / math.sin(beta))
    assert check_camera().matrix[0, 1] == 0.0


def test_project_known_points() -> None:
    cam = check_camera()
    P = np.array([[0.0, 0.0, 1.0], [-0.75, -0.5, 2.0], [0.1, 0.0, 0.8]])
    np.testing.assert_allclose(cam.project(P), [[500, 500], [200, 300], [600, 500]])
    np.testing.assert_allclose(cam.depths(P), [1.0, 2.0, 0.8])


def test_project_batched_and_matches_matrix() -> None:
    rng = np.random.default_rng(1)
    cam = check_camera(skew=math.radians(75))
    P = rng.uniform([-1, -1, 0.5], [1, 1, 3], size=(4, 7, 3))
    uv = cam.project(P)
    assert uv.shape == (4, 7, 2)
    hom = P @ cam.matrix.T
    np.testing.assert_allclose(uv, hom[..., :2] / hom[..., 2:])
    np.testing.assert_allclose(uv[2], cam.project(P[2]))


@given(
    u=st.floats(-200, 1200),
    v=st.floats(-200, 1200),
    beta_deg=st.floats(60, 120),
)
def test_normalized_inverts_pixels(u: float, v: float, beta_deg: float) -> None:
    cam = check_camera(skew=math.radians(beta_deg))
    xy = cam.normalized([[u, v]])
    np.testing.assert_allclose(cam.pixels(xy[:, 0], xy[:, 1]), [[u, v]], atol=1e-9)
    np.testing.assert_allclose(cam.project([[xy[0, 0] * 3, xy[0, 1] * 3, 3.0]]), [[u, v]], atol=1e-9)


def _finite_difference_rates(cam: Camera, X: np.ndarray, twist: np.ndarray, dt: float = 1e-6) -> np.ndarray:
    """d(u, v)/dt of a fixed point seen by a camera moving with twist (v, ω) in its own frame."""
    v, w = twist[:3], twist[3:]

    def moved(s: float) -> np.ndarray:
        return X + s * (-v - np.cross(w, X))

    return ((cam.project(moved(dt)) - cam.project(moved(-dt))) / (2 * dt)).ravel()


@settings(max_examples=150)
@given(
    u=st.floats(0, 999),
    v=st.floats(0, 999),
    Z=st.floats(0.2, 5.0),
    twist=st.lists(st.floats(-1, 1), min_size=6, max_size=6),
    beta_deg=st.sampled_from([90.0, 70.0, 85.0, 100.0, 115.0]),
)
def test_interaction_matrix_matches_finite_differences(
    u: float, v: float, Z: float, twist: list[float], beta_deg: float
) -> None:
    cam = check_camera(skew=math.radians(beta_deg))
    xy = cam.normalized([[u, v]])[0]
    X = np.array([[xy[0] * Z, xy[1] * Z, Z]])
    tw = np.array(twist)
    analytic = cam.interaction_matrix([[u, v]], [Z]) @ tw
    numeric = _finite_difference_rates(cam, X, tw)
    scale = max(1.0, float(np.abs(cam.interaction_matrix([[u, v]], [Z])).max()))
    np.testing.assert_allclose(analytic, numeric, atol=1e-6 * scale)


def test_skew_enters_only_the_u_rows() -> None:
    uv, Z = [[200.0, 300.0], [700.0, 650.0]], [2.0, 0.7]
    straight = check_camera()
    skewed = check_camera(skew=math.radians(70))
    # same normalised points in both cameras
    uv_skewed = skewed.pixels(*straight.normalized(uv).T)
    Ls, L0 = skewed.interaction_matrix(uv_skewed, Z), straight.interaction_matrix(uv, Z)
    Lx0 = L0 / straight.fx
    A = skewed.matrix[:2, :2]
    np.testing.assert_allclose(Ls.reshape(2, 2, 6), A @ Lx0.reshape(2, 2, 6))
    assert not np.allclose(Ls[0], L0[0])


def test_interaction_matrix_stacks_and_batches() -> None:
    cam = check_camera()
    rng = np.random.default_rng(2)
    uv = rng.uniform(0, 1000, size=(3, 5, 2))
    Z = rng.uniform(0.5, 2, size=(3, 5))
    L = cam.interaction_matrix(uv, Z)
    assert L.shape == (3, 10, 6)
    np.testing.assert_allclose(L[1, 4:6], cam.interaction_matrix(uv[1, 2:3], Z[1, 2:3]))
    np.testing.assert_allclose(cam.interaction_matrix(uv[0], 1.5), cam.interaction_matrix(uv[0], np.full(5, 1.5)))


def test_in_image_bounds_margin_and_depth() -> None:
    cam = Camera(**TABLE_I)
    assert cam.bounds == (0.0, 1023.0, 0.0, 767.0)
    cam.bounds = (1, 1023, 1, 767)
    uv = np.array([[0.5, 10], [1, 1], [1023, 767], [1024, 100], [500, 767.5], [np.nan, 100]])
    np.testing.assert_array_equal(cam.in_image(uv), [False, True, True, False, False, False])
    np.testing.assert_array_equal(cam.in_image(uv, margin=10), [False] * 6)
    np.testing.assert_array_equal(cam.in_image([[500, 400]] * 2, Z=[1.0, -1.0]), [True, False])
    assert cam.in_image(np.full((4, 3, 2), 300.0)).shape == (4, 3)
    with pytest.raises(ValueError):
        cam.bounds = (10, 5, 0, 1)


def test_from_config_mapping_and_object() -> None:
    cfg = dict(TABLE_I, skew_deg=90.0, umin=1, umax=1023, vmin=1, vmax=767)
    a = Camera.from_config(cfg)
    b = Camera.from_config(SimpleNamespace(**cfg))
    for cam in (a, b):
        assert cam.bounds == (1.0, 1023.0, 1.0, 767.0)
        assert cam.fx == pytest.approx(0.0048 / 4.65e-6)
        assert cam.matrix[0, 1] == 0.0
    c = Camera.from_config(dict(TABLE_I, skew_deg=80.0))
    assert c.bounds == (0.0, 1023.0, 0.0, 767.0)
    assert c.skew == pytest.approx(math.radians(80))
    with pytest.raises(ValueError, match="'ku'"):
        Camera.from_config({k: v for k, v in TABLE_I.items() if k != "ku"})


def test_points_behind_or_on_the_camera_plane() -> None:
    cam = check_camera()
    P = np.array([[0.1, 0.0, -1.0], [0.1, 0.0, 0.0], [0.0, 0.0, 0.0], [0.1, 0.0, 1.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        uv = cam.project(P)
        mask = cam.in_image(uv, Z=cam.depths(P))
    np.testing.assert_allclose(uv[0], [420, 500])  # mirrored through the optical centre
    assert not np.isfinite(uv[1]).all() and np.isnan(uv[2]).all()
    np.testing.assert_array_equal(mask, [False, False, False, True])


@pytest.mark.parametrize(
    "kwargs",
    [dict(f=0.0), dict(ku=-1.0), dict(width=0), dict(skew=0.0), dict(skew=math.pi)],
)
def test_invalid_intrinsics_raise(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        Camera(**{**TABLE_I, **kwargs})
