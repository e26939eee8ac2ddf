"""The collision world against hand-computed distances, and on the paper's cell."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from planner.cell import cell_files, load_cell
from planner.collision import CollisionWorld, ObstacleError
from planner.dcc import Dcc
from planner.robot import Robot
from planner.shapes import Shape
from planner.transforms import make_transform, rot_z

ONE_LINK = """<?xml version="1.0"?>
<robot name="one">
  <link name="base"/>
  <link name="arm"><collision name="geom"><origin xyz="{x} 0 0" rpy="{rpy}"/><geometry>{geom}</geometry></collision></link>
  <joint name="j" type="revolute"><parent link="base"/><child link="arm"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" velocity="1"/></joint>
</robot>
"""


def one_link(tmp_path: Path, geom: str, x: float = 0.0, rpy: str = "0 0 0") -> Robot:
    p = tmp_path / "one.urdf"
    p.write_text(ONE_LINK.format(geom=geom, x=x, rpy=rpy))
    return Robot.from_urdf(p)


def box_at(x: float, y: float = 0.0, z: float = 0.0, size: tuple[float, float, float] = (0.2, 0.2, 0.2), yaw: float = 0.0) -> Shape:
    return Shape("box", size, make_transform(rot_z(yaw), [x, y, z]))


R_BOX = float(np.hypot(0.1, 0.1))  # bounding-capsule radius of a 0.2 m cube
R_QUARTER = R_BOX / 2.0  # a 0.2 m cube is covered by four capsules, each bounding a 0.2 x 0.1 x 0.1 quarter


@pytest.mark.parametrize(
    "obstacle_x, expected",
    [(1.0, 1.0 - 0.1 - 0.1 - R_QUARTER), (0.5, 0.5 - 0.1 - 0.1 - R_QUARTER)],
)
def test_robot_box_is_bounded_by_its_capsules(tmp_path: Path, obstacle_x: float, expected: float) -> None:
    robot = one_link(tmp_path, '<box size="0.2 0.2 0.2"/>')
    world = CollisionWorld(robot, [box_at(obstacle_x)])
    d = world.distance(np.zeros(1))
    assert d == pytest.approx(expected, abs=1e-4)
    assert d <= obstacle_x - 0.2  # never more than the box-box distance


def _in_capsule(P: np.ndarray, cap: Shape) -> np.ndarray:
    a = cap.origin[:3, :3] @ [0.0, 0.0, -cap.size[1] / 2] + cap.origin[:3, 3]
    b = cap.origin[:3, :3] @ [0.0, 0.0, cap.size[1] / 2] + cap.origin[:3, 3]
    t = np.clip((P - a) @ (b - a) / max(float((b - a) @ (b - a)), 1e-30), 0.0, 1.0)
    return np.linalg.norm(P - (a + t[:, None] * (b - a)), axis=1) <= cap.size[0] + 1e-12


@pytest.mark.parametrize("seed", range(6))
def test_box_cover_contains_the_box_and_is_tighter(seed: int) -> None:
    """Every point of a box (its corners, faces and inside, random sizes and poses) lies in one
    of ``swept_spheres()``; a box the single capsule would pad by more than BOX_SPLIT_EXCESS
    gets four, whose farthest reach beyond the box is smaller than the single capsule's."""
    from planner.shapes import BOX_SPLIT_EXCESS
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    size = tuple(float(x) for x in rng.uniform(0.01, 0.2, 3))
    T = make_transform(Rotation.random(random_state=seed).as_matrix(), rng.uniform(-1, 1, 3))
    box = Shape("box", size, T)
    caps = box.swept_spheres()
    h = np.asarray(size) / 2.0
    local = np.vstack([np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h,
                       rng.uniform(-1, 1, (4000, 3)) * h,
                       np.where(rng.random((2000, 3)) < 0.34, np.sign(rng.uniform(-1, 1, (2000, 3))), rng.uniform(-1, 1, (2000, 3))) * h])
    P = local @ T[:3, :3].T + T[:3, 3]
    covered = np.zeros(len(P), dtype=bool)
    for cap in caps:
        assert cap.kind == "capsule"
        covered |= _in_capsule(P, cap)
    assert covered.all(), f"{(~covered).sum()} box points outside the cover of {size}"
    single = box.swept_sphere()
    b, c = sorted(h)[1], sorted(h)[0]
    assert len(caps) == (4 if np.hypot(b, c) - c > BOX_SPLIT_EXCESS else 1)
    if len(caps) == 4:
        assert max(cp.size[0] for cp in caps) == pytest.approx(single.size[0] / 2.0)


def test_the_camera_box_cover_gains_clearance_on_paper_simulation(monkeypatch: pytest.MonkeyPatch) -> None:
    """At a stall of paper-simulation's campaign (episode 48, seed 7) the camera was held
    6.9 mm from the elbow housing by its single bounding capsule (20.5 mm radius around a
    29 mm box); the four-capsule cover is farther there, yet never farther than FCL's
    distance between the URDF's own camera box and the housing's capsule."""
    import fcl

    import planner.shapes

    cell = load_cell("paper-simulation")
    q = np.array([-1.806, -0.26, -1.869, -1.891, 0.791, -0.521])

    def camera_housing(world: CollisionWorld) -> float:
        d = world.self_pair_distances(q)
        return min(float(x) for (a, b), x in zip(world.self_pairs, d) if {a, b} == {"link3", "camera"})

    world = CollisionWorld.from_cell(cell)
    cam = camera_housing(world)
    with monkeypatch.context() as m:
        m.setattr(planner.shapes, "BOX_SPLIT_EXCESS", np.inf)
        single = camera_housing(CollisionWorld.from_cell(cell))
    assert single == pytest.approx(0.0069, abs=2e-4) and cam > single + 0.001
    robot = world.robot
    bodies = robot.body_transforms(q[None])[0]

    def fcl_object(name: str) -> fcl.CollisionObject:
        bs = next(bs for bs in robot.shapes if bs.shape.name == name)
        T = bodies[bs.body] @ bs.shape.origin
        return fcl.CollisionObject(bs.shape.fcl_geometry(), fcl.Transform(T[:3, :3], T[:3, 3]))

    urdf_shapes = fcl.distance(fcl_object("camera_body"), fcl_object("forearm_cable_housing"), fcl.DistanceRequest(), fcl.DistanceResult())
    assert cam <= urdf_shapes + 1e-6


def test_robot_box_overlap_is_a_collision(tmp_path: Path) -> None:
    robot = one_link(tmp_path, '<box size="0.2 0.2 0.2"/>')
    world = CollisionWorld(robot, [box_at(0.15)])
    assert world.collides(np.zeros(1)) and world.distance(np.zeros(1)) < 0


def test_box_distance_follows_the_joint(tmp_path: Path) -> None:
    robot = one_link(tmp_path, '<sphere radius="0.1"/>', x=0.5)
    world = CollisionWorld(robot, [box_at(0.0, 1.0)])
    assert world.distance(np.array([np.pi / 2])) == pytest.approx(0.3, abs=1e-5)
    # at q = 0 the sphere is at (0.5, 0): nearest box point is its corner (0.1, 0.9)
    assert world.distance(np.zeros(1)) == pytest.approx(np.hypot(0.4, 0.9) - 0.1, abs=1e-5)


def test_fcl_flat_pair_degeneracy() -> None:
    """Why the robot gets swept-sphere shapes: FCL over-estimates box-box distance at 45 deg."""
    import fcl

    req = fcl.DistanceRequest(enable_signed_distance=True)
    a = fcl.CollisionObject(fcl.Box(0.2, 0.2, 0.2), fcl.Transform(rot_z(np.pi / 4), np.array([0.0, 0.5, 0.0])))
    b = fcl.CollisionObject(fcl.Box(0.2, 0.2, 0.2), fcl.Transform(np.eye(3), np.array([0.0, 1.0, 0.0])))
    true = 0.4 - 0.1 * np.sqrt(2.0)
    raw = fcl.distance(a, b, req, fcl.DistanceResult())
    assert raw > true + 0.01, "FCL fixed this; swept_sphere() may no longer be needed"
    for yaw in (0.0, np.pi / 4, np.pi / 2, np.pi, np.pi / 4 + 1e-6, 0.3):
        robot_box = Shape("box", (0.2, 0.2, 0.2), make_transform(rot_z(yaw), [0.0, 0.5, 0.0]))
        cap = robot_box.swept_sphere()
        obj = fcl.CollisionObject(cap.fcl_geometry(), fcl.Transform(cap.origin[:3, :3], cap.origin[:3, 3]))
        d = fcl.distance(obj, b, req, fcl.DistanceResult())
        assert d <= 0.4 - 0.1 * (abs(np.cos(yaw)) + abs(np.sin(yaw))) + 1e-6


@pytest.mark.parametrize(
    "obstacle_x, expected",
    [(0.5, 0.5 - 0.1 - 0.05), (0.2, 0.05), (0.13, -0.02)],
)
def test_capsule_box_distance(tmp_path: Path, obstacle_x: float, expected: float) -> None:
    # capsule along the world y axis (rpy rotates its z onto y): radius 0.05, cylinder part 0.4
    robot = one_link(tmp_path, '<capsule radius="0.05" length="0.4"/>', rpy="1.5707963267948966 0 0")
    world = CollisionWorld(robot, [box_at(obstacle_x)])
    assert world.distance(np.zeros(1)) == pytest.approx(expected, abs=1e-4)
    assert world.collides(np.zeros(1)) == (expected < 0)


def test_capsule_end_cap_distance(tmp_path: Path) -> None:
    robot = one_link(tmp_path, '<capsule radius="0.05" length="0.4"/>', rpy="1.5707963267948966 0 0")
    # box centred beyond the capsule's end on y: cap centre at y = 0.2, box face at y = 0.5 - 0.1
    world = CollisionWorld(robot, [box_at(0.0, 0.5)])
    assert world.distance(np.zeros(1)) == pytest.approx(0.4 - 0.2 - 0.05, abs=1e-4)


def test_no_obstacles_is_infinitely_far(tmp_path: Path) -> None:
    robot = one_link(tmp_path, '<sphere radius="0.1"/>')
    world = CollisionWorld(robot, [])
    assert world.distance(np.zeros(1)) == np.inf and not world.collides(np.zeros(1))


def test_body_distances_are_per_body(experiment_world: CollisionWorld, experiment_cell) -> None:
    d = experiment_world.body_distances(experiment_cell.q0)
    assert d.shape == (6,)
    assert d.min() == pytest.approx(experiment_world.distance(experiment_cell.q0))


def test_paper_cell_start_is_free_and_the_table_is_hard(experiment_world: CollisionWorld, experiment_cell) -> None:
    assert not experiment_world.collides(experiment_cell.q0)
    assert experiment_world.distance(experiment_cell.q0) > 0.05
    # shoulder forward, elbow bent down: the wrist goes into the table
    q = np.radians([90, 45, 90, 0, 0, 0])
    assert experiment_world.collides(q) and experiment_world.distance(q) < 0


def test_batched_queries_match(experiment_world: CollisionWorld, rng: np.random.Generator) -> None:
    robot = experiment_world.robot
    Q = rng.uniform(robot.lower, robot.upper, size=(40, 6))
    d = experiment_world.distance(Q)
    c = experiment_world.collides(Q)
    assert d.shape == (40,) and c.dtype == bool
    for i, q in enumerate(Q):
        assert d[i] == experiment_world.distance(q)
        assert c[i] == experiment_world.collides(q)
        assert c[i] == (d[i] <= 0)


def test_self_collision_option(experiment_cell, rng: np.random.Generator) -> None:
    """Self-collision only ever lowers distances; ignored pairs drop out; a pair counts for
    the body farther down the chain (planner/collision.py says why that is sound)."""
    free = CollisionWorld(Robot.from_cell(experiment_cell), _obstacles(experiment_cell))
    selfw = CollisionWorld(free.robot, free.obstacles, self_collision=True)
    for x in rng.uniform(free.robot.lower, free.robot.upper, size=(50, 6)):
        assert selfw.distance(x) <= free.distance(x) + 1e-12
        # the first body is before every other in the chain (the base is adjacent to it)
        assert selfw.body_distances(x)[0] == free.body_distances(x)[0]
    ignored = CollisionWorld(free.robot, free.obstacles, self_collision=True, ignore_pairs=[["link2", "gripper"]])
    assert len(ignored.self_pairs) < len(selfw.self_pairs) and ("link2", "gripper") not in ignored.self_pairs


def _obstacles(cell) -> list[Shape]:
    return [Shape(o.shape, tuple(o.size), o.pose.matrix(), o.name) for o in cell.obstacles]


BUNDLED = [load_cell(p).name for p in cell_files(Path(str(resources.files("planner.cells"))))]
# share of uniform random configurations within the joint limits that self-collide with the
# allowed-collision file applied: the A465 about 2 %; the UR5 (joints over ±180-270°, one
# capsule per link around its mesh: the wrist's capsules meet the forearm's whenever the wrist
# folds back) about 46 %
SELF_HIT_SHARE = {"ur5-shelf": 0.6}


@pytest.mark.parametrize("cell_name", BUNDLED)
def test_self_collision_is_on_and_usable(cell_name: str, rng: np.random.Generator) -> None:
    """Every bundled cell checks self-collision; its start is clear of every self pair by
    more than the self margin; random configurations are rarely but sometimes colliding (with every
    non-adjacent pair checked, all of them are: the allowed-collision file is what makes
    self-collision usable)."""
    cell = load_cell(cell_name)
    assert cell.collision.self_collision, f"{cell_name} does not check self-collision"
    world = CollisionWorld.from_cell(cell)
    assert world.self_collision and world.self_pairs and world.self_margin == cell.collision.self_delta
    assert world.self_pair_distances(cell.q0).min() > world.self_margin
    Q = rng.uniform(world.robot.lower, world.robot.upper, size=(10_000, world.robot.dof))  # the A465's own contacts are rare (~0.1 %: the gripper on the base)
    hits = CollisionWorld(world.robot, [], self_collision=True, ignore_pairs=world_ignored(cell)).collides(Q)
    assert 0 < hits.sum() < SELF_HIT_SHARE.get(cell_name, 0.2) * len(Q)
    everything = CollisionWorld(world.robot, [], self_collision=True)
    assert everything.collides(Q).all()


def world_ignored(cell) -> list[list[str]]:
    from planner.acm import robot_ignore_pairs

    return [list(p) for p in cell.collision.ignore_pairs] + robot_ignore_pairs(cell.urdf_path())


def _fcl_self_contacts(world: CollisionWorld, q: np.ndarray) -> list[tuple[str, str, float]]:
    """Independent truth: FCL's collide on the URDF's own shapes (boxes, cylinders, capsules,
    not the world's bounding capsules), for every link pair the world checks: (link, link,
    penetration depth) of each pair in contact."""
    import fcl

    robot = world.robot
    Tb = robot.body_transforms(q)
    geom = {"box": lambda s: fcl.Box(*s.size), "cylinder": lambda s: fcl.Cylinder(*s.size), "capsule": lambda s: fcl.Capsule(*s.size),
            "sphere": lambda s: fcl.Sphere(s.size[0])}
    objs: dict[str, list] = {}
    for bs in robot.shapes:
        T = (Tb[bs.body] if bs.body >= 0 else np.eye(4)) @ bs.shape.origin
        objs.setdefault(bs.link, []).append(fcl.CollisionObject(geom[bs.shape.kind](bs.shape), fcl.Transform(T[:3, :3], T[:3, 3])))
    hits = []
    for a, b in sorted({tuple(sorted(p)) for p in world.self_pairs}):
        for oa in objs[a]:
            for ob in objs[b]:
                res = fcl.CollisionResult()
                if fcl.collide(oa, ob, fcl.CollisionRequest(num_max_contacts=1, enable_contact=True), res):
                    hits.append((a, b, max(c.penetration_depth for c in res.contacts)))
    return hits


@pytest.mark.parametrize("cell_name", BUNDLED)
def test_a_truly_self_colliding_configuration_is_rejected(cell_name: str) -> None:
    """A configuration where FCL finds two of the URDF's own shapes interpenetrating by more
    than 2 mm (a pair the world checks) is never certified: DCC gives no box around it,
    refuses every segment from it and every box containing it. (paper-simulation and
    ur5-shelf checked no self-collision before: DCC certified such configurations there.)"""
    cell = load_cell(cell_name)
    world = CollisionWorld.from_cell(cell)
    dcc = Dcc(world)
    robot = world.robot
    rng = np.random.default_rng(3)
    for _ in range(2000):
        q = rng.uniform(robot.lower, robot.upper)
        if world.obstacles and world.pair_distances(q).min() <= world.margin:
            continue  # an obstacle would reject it anyway: only self-collision may decide here
        contacts = [c for c in _fcl_self_contacts(world, q) if c[2] > 2e-3]
        if contacts:
            break
    else:
        raise AssertionError(f"{cell_name}: no truly self-colliding configuration among 2000 random ones")
    assert world.collides(q), contacts
    assert dcc.box_at(q) is None
    assert not dcc.check(q, q + 1e-3).free
    assert not dcc.certify_box(q - 1e-4, q + 1e-4)[0]


def _capsule_distance_by_sampling(world: CollisionWorld, q: np.ndarray, i: int, n: int = 4001) -> float:
    """Independent distance of self pair i (two capsules: their axes' distance less the
    radii), by brute force over n points along each axis (within |p1 − p0| / (n − 1) of the
    exact value)."""
    P0, P1 = world.segments(q)
    a, b = world._pa[i], world._pb[i]
    t = np.linspace(0.0, 1.0, n)[:, None]
    A = P0[a] + t * (P1[a] - P0[a])
    B = P0[b] + t * (P1[b] - P0[b])
    d = np.sqrt(((A[:, None, :] - B[None, :, :]) ** 2).sum(axis=2)).min()
    return float(d - world._rad[a] - world._rad[b])


def test_a_self_pair_between_the_self_margin_and_the_margin_is_accepted(simulation_cell) -> None:
    """paper-simulation keeps self pairs 5 mm apart (``self_margin``) and the environment 10 mm
    (``margin``; no obstacles there). A configuration whose nearest self pair is 6-9 mm apart
    (checked by brute force on the capsule axes) is certified, with a box around it, against
    that pair's own margin: η = d − δ_s − ε. With the self margin defaulting to the margin
    the same configuration is refused."""
    cell = simulation_cell
    world = CollisionWorld.from_cell(cell)
    assert world.self_collision and world.self_margin == 0.005 < world.margin == 0.01
    dcc = Dcc(world)
    robot = world.robot
    rng = np.random.default_rng(8)
    for _ in range(20000):
        q = rng.uniform(robot.lower, robot.upper)
        d = world.self_pair_distances(q)
        if 0.006 < d.min() < 0.009:
            break
    else:
        raise AssertionError("no configuration with a self pair 6-9 mm apart")
    i = int(np.argmin(d))
    truth = _capsule_distance_by_sampling(world, q, i)
    assert 0.006 - 1e-4 < truth < 0.009 + 1e-4 and abs(truth - d[i]) < 1e-4
    eta = dcc.eta_channels(q)
    assert eta.min() > 0 and np.isclose(eta.min(), d.min() - 0.005 - world.distance_tolerance, atol=1e-12)
    box = dcc.box_at(q)
    assert box is not None and np.all(box[1] > box[0])
    assert dcc.certify_box(q - 1e-5, q + 1e-5)[0]
    padded = cell.model_copy(update={"collision": cell.collision.model_copy(update={"self_margin": None})})
    strict = Dcc(CollisionWorld.from_cell(padded))
    assert strict.self_margin == strict.margin == 0.01
    assert strict.box_at(q) is None and not strict.certify_box(q - 1e-5, q + 1e-5)[0]


def test_margins_are_validated_at_the_boundary(a465) -> None:
    for kw in ({"margin": -0.001}, {"self_margin": -1e-9}, {"self_margin": float("nan")}, {"margin": float("inf")}):
        with pytest.raises(ObstacleError, match="margin: must be a finite distance >= 0 m"):
            CollisionWorld(a465, [], self_collision=True, **kw)
    w = CollisionWorld(a465, [], margin=0.02, self_collision=True)
    assert w.self_margin == 0.02
    assert Dcc(w).self_margin == 0.02 and Dcc(w, margin=0.03).self_margin == 0.03 and Dcc(w, self_margin=0.0).self_margin == 0.0
    with pytest.raises(ValueError, match="finite and >= 0"):
        Dcc(w, self_margin=-0.001)


def test_a_folded_arm_truly_self_collides(simulation_cell) -> None:
    """Shoulder back, elbow and wrist folded: the gripper is pushed into the base column.
    Checked on the URDF's own shapes (the gripper's box inside the base cylinder), not only
    on their bounding capsules."""
    cell = simulation_cell.model_copy(update={"collision": simulation_cell.collision.model_copy(update={"self_collision": True})})
    world = CollisionWorld.from_cell(cell)  # no obstacles: only self-collision
    q = np.radians([0.0, -90.0, -110.0, 0.0, -70.0, 0.0])
    assert world.robot.within_limits(q)
    assert world.collides(q) and world.distance(q) < -0.05
    d = dict(zip(world.self_pairs, world.self_pair_distances(q)))
    assert min(v for k, v in d.items() if set(k) == {"gripper", "base_link"}) < -0.05
    robot = world.robot
    base = next(bs.shape for bs in robot.shapes if bs.link == "base_link")
    grip = next(bs for bs in robot.shapes if bs.link == "gripper" and bs.shape.kind == "box")
    T = robot.body_transforms(q)[grip.body]
    rng = np.random.default_rng(0)
    pts = grip.shape.sample_surface(rng, 20000) @ T[:3, :3].T + T[:3, 3]
    local = (pts - base.origin[:3, 3]) @ base.origin[:3, :3]
    inside = (np.hypot(local[:, 0], local[:, 1]) < base.size[0]) & (np.abs(local[:, 2]) < base.size[1] / 2)
    assert inside.mean() > 0.05
    assert not CollisionWorld(robot, [], self_collision=False).collides(q)


def test_allowed_collision_file_is_current_and_regenerates(tmp_path: Path) -> None:
    """The bundled robot's file matches its URDF, the CLI regenerates it identically, and a
    file made for another URDF is refused with a message that says how to regenerate."""
    import shutil
    import subprocess
    import sys

    from planner import acm

    urdf = Path(acm.__file__).parent / "robots" / "crs_a465.urdf"
    bundled = acm.load(acm.acm_path(urdf), urdf)
    disabled = {frozenset(p) for p in bundled.disabled}
    assert frozenset(("base_link", "link2")) in disabled and frozenset(("gripper", "link4")) in disabled
    assert not any(p.reason == "always" and p.collided == 0 and p.within < acm.ALWAYS for p in bundled.pairs)
    out = tmp_path / "a465.acm.toml"
    exe = Path(sys.executable).parent / "servoplan"
    cmd = [str(exe)] if exe.is_file() else [sys.executable, "-m", "clients.cli"]
    run = subprocess.run([*cmd, "robot", "acm", str(urdf), "--samples", str(bundled.samples), "--seed", str(bundled.seed), "-o", str(out)], capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stdout + run.stderr
    assert {frozenset(p) for p in acm.load(out, urdf).disabled} == disabled
    other = tmp_path / "crs_a465.urdf"
    shutil.copy(urdf, other)
    other.write_text(other.read_text() + "<!-- changed -->\n")
    shutil.copy(out, acm.acm_path(other))
    with pytest.raises(acm.AcmError, match="regenerate it with `servoplan robot acm crs_a465.urdf`"):
        acm.robot_ignore_pairs(other)
    acm.acm_path(other).write_text("urdf_sha256 = 3\n")
    with pytest.raises(acm.AcmError, match="crs_a465.acm.toml: missing field 'samples'"):
        acm.robot_ignore_pairs(other)


def _capsule_box_truth(T: np.ndarray, r: float, length: float, box_T: np.ndarray, size: np.ndarray) -> float:
    """An achieved capsule-box distance (two actual points, so >= the truth; equal to it up
    to scipy's tolerance, the segment-to-box distance being convex along the segment)."""
    from scipy.optimize import minimize_scalar

    h = np.asarray(size) / 2.0

    def seg(t: float) -> float:
        p = T[:3, 3] + t * T[:3, 2]
        local = (p - box_T[:3, 3]) @ box_T[:3, :3]
        return float(np.linalg.norm(np.maximum(np.abs(local) - h, 0.0)))

    half = length / 2.0
    res = minimize_scalar(seg, bounds=(-half, half), method="bounded", options={"xatol": 1e-12})
    return min(res.fun, seg(-half), seg(half)) - r


def _achieved_body_distances(world: CollisionWorld, q: np.ndarray) -> np.ndarray:
    """Per body, the smallest achieved capsule-box distance (independent of the kernels:
    numpy forward kinematics, scipy along each capsule's axis)."""
    out = np.full(world.n_bodies, np.inf)
    poses = world.shape_poses(q)
    for s, bs in enumerate(world.shapes):
        length = bs.shape.size[1] if bs.shape.kind == "capsule" else 0.0
        for ob in world.obstacles:
            out[bs.body] = min(out[bs.body], _capsule_box_truth(poses[s], bs.shape.size[0], length, ob.origin, np.asarray(ob.size)))
    return out


def test_world_distances_never_exceed_the_truth(experiment_world: CollisionWorld, rng: np.random.Generator) -> None:
    """Over random configurations of the paper's cell (distances 0 to ~0.9 m), every body's
    distance is at most ε above an achieved capsule-box distance (so above the truth), and
    pruning changes nothing. The old FCL-based world failed this by up to 9 mm."""
    w = experiment_world
    robot = w.robot
    worst, seen = -np.inf, []
    for q in rng.uniform(robot.lower, robot.upper, size=(250, robot.dof)):
        got = w.body_distances(q)
        np.testing.assert_array_equal(got, w.body_distances(q, exhaustive=True))
        truth = _achieved_body_distances(w, q)
        apart = truth > 0
        assert np.all(got[~apart] <= 0)
        worst = max(worst, float(np.max(got[apart] - truth[apart])))
        seen.append(truth[apart].max())
    assert worst <= 1e-6, worst  # the old FCL world: > 1e-5 here
    assert max(seen) > 0.5


def test_fcl_over_estimates_capsule_box_far_from_contact(experiment_world: CollisionWorld, rng: np.random.Generator) -> None:
    """Why the world does not use FCL: on random configurations, FCL's capsule-box distance
    (capsule first, as the old world called it) exceeds the achieved truth by millimetres
    far from contact; the exact kernel does not, on the same pairs."""
    import fcl

    w = experiment_world
    req = fcl.DistanceRequest(enable_signed_distance=True)
    obs = [fcl.CollisionObject(fcl.Box(*o.size), fcl.Transform(o.origin[:3, :3], o.origin[:3, 3])) for o in w.obstacles]
    caps = [fcl.CollisionObject(fcl.Capsule(bs.shape.size[0], bs.shape.size[1]), fcl.Transform()) for bs in w.shapes]
    gaps = []  # (FCL - exact, q, shape, obstacle)
    for q in rng.uniform(w.robot.lower, w.robot.upper, size=(1000, w.robot.dof)):
        poses = w.shape_poses(q)
        exact = w.pair_distances(q)
        for s in range(len(caps)):
            caps[s].setTransform(fcl.Transform(poses[s][:3, :3], poses[s][:3, 3]))
            for o in range(len(obs)):
                if exact[s, o] > 0.1:
                    gaps.append((fcl.distance(caps[s], obs[o], req, fcl.DistanceResult()) - exact[s, o], q, s, o))
    gaps.sort(key=lambda g: -g[0])
    worst_fcl = 0.0
    for _, q, s, o in gaps[:20]:
        bs, ob = w.shapes[s], w.obstacles[o]
        T = w.shape_poses(q)[s]
        truth = _capsule_box_truth(T, bs.shape.size[0], bs.shape.size[1], ob.origin, np.asarray(ob.size))
        caps[s].setTransform(fcl.Transform(T[:3, :3], T[:3, 3]))
        worst_fcl = max(worst_fcl, fcl.distance(caps[s], obs[o], req, fcl.DistanceResult()) - truth)
        assert w.pair_distances(q)[s, o] <= truth + 1e-6
    print(f"FCL over-estimate beyond 10 cm: {worst_fcl * 1e3:.2f} mm")
    assert worst_fcl > 5e-4, "FCL fixed this; it could be a baseline again"  # the old world assumed <= 2e-4


def test_world_other_obstacle_kinds(tmp_path: Path, rng: np.random.Generator) -> None:
    """Cylinder, sphere and capsule obstacles against a capsule arm: never above an
    achieved distance (dense points of both solids), and within 2 mm of it."""
    from scipy.spatial import cKDTree

    robot = one_link(tmp_path, '<capsule radius="0.04" length="0.3"/>', x=0.3, rpy="0 1.5707963267948966 0")
    obstacles = [
        Shape("cylinder", (0.08, 0.25), make_transform(rot_z(0.3) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]), [0.2, 0.45, 0.0])),
        Shape("sphere", (0.06,), make_transform(np.eye(3), [-0.4, 0.1, 0.1])),
        Shape("capsule", (0.03, 0.2), make_transform(rot_z(1.0), [0.0, -0.5, 0.05])),
    ]
    for ob in obstacles:
        w = CollisionWorld(robot, [ob])
        cap = w.shapes[0].shape
        ob_tree = cKDTree(_solid_points(ob, rng, 40000))
        for q in np.linspace(-3.0, 3.0, 13):
            got = w.distance(np.array([q]))
            T = w.shape_poses(np.array([q]))[0]
            arm = _solid_points(Shape("capsule", cap.size, T), rng, 40000)
            # exact below the bound, inf beyond it: either way both assertions decide as with an unbounded query
            bound = max(got, 0.0) + 0.01
            achieved = float(ob_tree.query(arm, distance_upper_bound=bound)[0].min())
            assert got <= achieved + w.distance_tolerance
            if got > 0:
                assert achieved - got < 2e-3
            else:  # overlapping solids: their surfaces meet, up to the samples' spacing
                assert achieved < 5e-3


def _solid_points(shape: Shape, rng: np.random.Generator, n: int) -> np.ndarray:
    """Points of the solid (on its surface), in the world (the shape's own sampler)."""
    return shape.sample_surface(rng, n)


def test_world_rejects_unknown_obstacle_kind(tmp_path: Path) -> None:
    robot = one_link(tmp_path, '<sphere radius="0.1"/>')
    with pytest.raises(ValueError, match="unsupported shape kind"):
        CollisionWorld(robot, [Shape("mesh", (1.0, 1.0, 1.0), np.eye(4), "scan")])


@pytest.mark.parametrize("name", ["paper-experiment", "ur5-shelf"])
def test_batch_queries_equal_row_by_row(name: str) -> None:
    """The compiled batch path of distance/collides gives exactly the per-configuration answers."""
    world = CollisionWorld.from_cell(load_cell(name))
    rng = np.random.default_rng(3)
    Q = rng.uniform(world.robot.lower, world.robot.upper, (300, world.robot.dof))
    rows = np.array([world.body_distances(q).min() for q in Q])
    assert np.array_equal(world.distance(Q), rows)
    assert np.array_equal(world.collides(Q), rows <= 0.0)
    assert np.array_equal(world.collides(Q, exhaustive=True), np.array([world.body_distances(q, True).min() <= 0.0 for q in Q]))
    assert 0 < int((rows <= 0.0).sum()) < len(Q)
