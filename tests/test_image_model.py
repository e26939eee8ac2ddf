import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from controller.camera import Camera
from controller.image_model import ImageModel, camera_mount
from planner.robot import Robot
from planner.transforms import inv_transform, make_transform, rot_x, rot_y, rot_z

URDF = Path(__file__).resolve().parents[1] / "planner" / "robots" / "crs_a465.urdf"


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot.from_urdf(URDF)


@pytest.fixture(scope="module")
def camera() -> Camera:
    cam = Camera(0.0048, 1 / 4.65e-6, 1 / 4.65e-6, 512, 384, 1024, 768)
    cam.bounds = (1, 1023, 1, 767)
    return cam


def random_rotation(rng: np.random.Generator, max_angle: float = math.pi) -> np.ndarray:
    a, b, c = rng.uniform(-max_angle, max_angle, 3)
    return rot_z(a) @ rot_y(b) @ rot_x(c)


def target_in_front(model: ImageModel, q: np.ndarray, rng: np.random.Generator, depth: float = 0.3) -> np.ndarray:
    """A target pose ``depth`` along the optical axis at q, randomly turned about its origin."""
    return model.camera_pose(q) @ make_transform(random_rotation(rng), [0.0, 0.0, depth])


def model_with_points(robot: Robot, camera: Camera, n: int = 10, seed: int = 0) -> ImageModel:
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.05, 0.05, size=(n, 3))  # non-coplanar, like the paper's 10 points
    return ImageModel(robot, camera, camera_mount(robot), np.eye(4), points)


def sample_q(robot: Robot, rng: np.random.Generator, m: int | None = None) -> np.ndarray:
    size = robot.dof if m is None else (m, robot.dof)
    return rng.uniform(0.9 * robot.lower, 0.9 * robot.upper, size=size)


def test_camera_mount_is_inverse_of_papers_cTe(robot: Robot) -> None:
    cTe = make_transform(rot_z(math.radians(90)) @ rot_y(math.radians(-12.5)), [0.0, -0.085, 0.070])
    np.testing.assert_allclose(camera_mount(robot), inv_transform(cTe), atol=1e-9)
    with pytest.raises(ValueError, match="does not move with"):
        camera_mount(robot, "link3")


def test_camera_pose_and_eq2(robot: Robot, camera: Camera) -> None:
    rng = np.random.default_rng(3)
    model = model_with_points(robot, camera)
    q = sample_q(robot, rng)
    bTo = target_in_front(model, q, rng)
    model.bTo = bTo
    eTc = camera_mount(robot)
    np.testing.assert_allclose(model.camera_pose(q), robot.fk(q) @ eTc, atol=1e-12)
    # eq. 2 literally: p = C [I|0] cTe (bTe)^-1 bTo oP
    oP = np.c_[model.points_o, np.ones(model.n)].T
    hom = camera.matrix @ np.eye(3, 4) @ inv_transform(eTc) @ inv_transform(robot.fk(q)) @ bTo @ oP
    np.testing.assert_allclose(model.features(q), (hom[:2] / hom[2]).T, atol=1e-8)
    np.testing.assert_allclose(model.depths(q), model.points_in_camera(q)[:, 2])
    assert np.all((model.depths(q) > 0.2) & (model.depths(q) < 0.4))


def test_target_on_optical_axis_projects_to_principal_point(robot: Robot, camera: Camera) -> None:
    q = np.array([0.2, 0.3, -0.4, 0.5, 0.6, -0.7])
    model = ImageModel(robot, camera, camera_mount(robot), np.eye(4), [[0.0, 0.0, 0.0], [0.0, 0.0, 0.1]])
    model.bTo = model.camera_pose(q) @ make_transform(rot_x(0.4), [0.0, 0.0, 0.5])
    np.testing.assert_allclose(model.features(q)[0], [512, 384], atol=1e-9)
    assert model.depths(q)[0] == pytest.approx(0.5)


def test_image_jacobian_matches_central_differences(robot: Robot, camera: Camera) -> None:
    rng = np.random.default_rng(4)
    model = model_with_points(robot, camera)
    h = 1e-6
    for _ in range(20):
        q = sample_q(robot, rng)
        model.bTo = target_in_front(model, q, rng)
        uv, J = model.features_and_jacobian(q)
        assert J.shape == (2 * model.n, robot.dof)
        np.testing.assert_allclose(uv, model.features(q))
        numeric = np.empty_like(J)
        for k in range(robot.dof):
            dq = np.zeros(robot.dof)
            dq[k] = h
            numeric[:, k] = ((model.features(q + dq) - model.features(q - dq)) / (2 * h)).ravel()
        assert np.abs(J - numeric).max() <= 1e-5 * np.abs(J).max()


def test_image_jacobian_is_L_V_J(robot: Robot, camera: Camera) -> None:
    """The chain of the brief: interaction matrix · flange-to-camera twist map · robot Jacobian."""
    rng = np.random.default_rng(5)
    model = model_with_points(robot, camera)
    q = sample_q(robot, rng)
    model.bTo = target_in_front(model, q, rng)
    uv, J = model.features_and_jacobian(q)
    Tc, pe = model.camera_pose(q), robot.fk(q)[:3, 3]
    R, r = Tc[:3, :3], Tc[:3, 3] - pe
    V = np.zeros((6, 6))
    V[:3, :3] = V[3:, 3:] = R.T
    V[:3, 3:] = -R.T @ np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])  # ω × r = −[r]× ω
    L = camera.interaction_matrix(uv, model.depths(q))
    np.testing.assert_allclose(J, L @ V @ robot.jacobian(q), rtol=1e-9, atol=1e-6)


def test_batched_equals_looped(robot: Robot, camera: Camera) -> None:
    rng = np.random.default_rng(6)
    model = model_with_points(robot, camera, n=7)
    Q = sample_q(robot, rng, 12)
    model.bTo = target_in_front(model, Q[0], rng)
    uv_b, J_b = model.features_and_jacobian_batch(Q)
    ev = model.evaluate_batch(Q)
    assert uv_b.shape == (12, 7, 2) and J_b.shape == (12, 14, robot.dof) and ev.depths.shape == (12, 7)
    np.testing.assert_allclose(model.features_batch(Q), uv_b)
    np.testing.assert_allclose(ev.uv, uv_b)
    np.testing.assert_allclose(ev.jacobian, J_b)
    for i, q in enumerate(Q):
        uv, J = model.features_and_jacobian(q)
        np.testing.assert_allclose(uv_b[i], uv, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(J_b[i], J, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(ev.depths[i], model.depths(q))
        np.testing.assert_allclose(model.camera_pose_batch(Q)[i], model.camera_pose(q))
        np.testing.assert_allclose(model.points_in_camera_batch(Q)[i], model.points_in_camera(q))


def test_compiled_chain_equals_numpy_path(robot: Robot) -> None:
    """The compiled pass (serial revolute chains) and the numpy one give the same pixels,
    Jacobians and depths up to rounding, with a skewed camera too, and follow a new mount."""
    rng = np.random.default_rng(11)
    skewed = Camera(0.0048, 1 / 4.65e-6, 1 / 4.4e-6, 500, 390, 1024, 768, math.radians(89.0))
    for cam in (Camera(0.0048, 1 / 4.65e-6, 1 / 4.65e-6, 512, 384, 1024, 768), skewed):
        model = model_with_points(robot, cam, n=9, seed=3)
        assert model._chain() is not None
        Q = sample_q(robot, rng, 40)
        model.bTo = target_in_front(model, Q[0], rng)
        for _ in range(2):
            a, b = model.evaluate_batch(Q), model.evaluate_batch_numpy(Q)
            for x, y in zip(a, b):
                assert x.shape == y.shape
                np.testing.assert_allclose(x, y, rtol=1e-11, atol=1e-9 * np.abs(y).max())
            model.eTc = model.eTc @ make_transform(rot_z(0.1), [0.01, 0.0, 0.0])
        np.testing.assert_allclose(model.evaluate_batch(Q[:1]).uv[0], model.features(Q[0]), rtol=1e-12)


def test_target_estimate_is_settable(robot: Robot, camera: Camera) -> None:
    rng = np.random.default_rng(7)
    model = model_with_points(robot, camera)
    q = sample_q(robot, rng)
    model.bTo = target_in_front(model, q, rng)
    before = model.features(q)
    shifted = make_transform(t=[0.01, 0.0, 0.0]) @ model.bTo
    model.bTo = shifted
    np.testing.assert_allclose(model.bTo, shifted)
    np.testing.assert_allclose(model.points_b, model.points_o @ shifted[:3, :3].T + shifted[:3, 3])
    assert not np.allclose(model.features(q), before)
    with pytest.raises(ValueError, match="rigid"):
        model.bTo = np.diag([2.0, 1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="4, 4"):
        model.eTc = np.eye(3)


def test_points_behind_the_camera_are_reported_not_raised(robot: Robot, camera: Camera) -> None:
    rng = np.random.default_rng(8)
    q = sample_q(robot, rng)
    model = ImageModel(robot, camera, camera_mount(robot), np.eye(4), [[0.02, 0.01, -0.3], [0.05, 0.0, 0.0]])
    model.bTo = model.camera_pose(q)  # object frame = camera frame: first point behind, second in its plane
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Z = model.depths(q)
        uv, J = model.features_and_jacobian(q)
        ev = model.evaluate_batch(np.stack([q, q]))
    np.testing.assert_allclose(Z, [-0.3, 0.0], atol=1e-12)
    assert np.isfinite(uv[0]).all() and np.isfinite(J[:2]).all()
    assert not (np.abs(uv[1]) < 1e6).all()  # Z is 0 up to round-off: far off the image, or inf/nan
    np.testing.assert_array_equal(camera.in_image(uv, Z=Z), [False, False])
    np.testing.assert_allclose(ev.depths, [Z, Z], atol=1e-12)


def test_bad_shapes_raise(robot: Robot, camera: Camera) -> None:
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        ImageModel(robot, camera, camera_mount(robot), np.eye(4), np.zeros((4, 2)))
    model = model_with_points(robot, camera)
    with pytest.raises(ValueError, match="configurations"):
        model.features_batch(np.zeros((3, robot.dof + 1)))
