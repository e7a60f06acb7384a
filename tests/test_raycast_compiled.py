"""The compiled simulator (a2maml/sim/kernels.py) against the numpy reference: byte-identical
sensor arrays on random scenes (hypothesis), byte-identical trails, the same overlap, pose and
nominal-speed answers, and the backend switch with its fallbacks."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from a2maml.sim import CameraConfig, LidarConfig, SimConfig, make_sim
from a2maml.sim import kernels
from a2maml.sim.actors import nominal_s
from a2maml.sim.behaviour import BehaviourConfig, BehaviourPolicy
from a2maml.sim.geometry import Path, PathTable, boxes_overlap, boxes_overlap_any
from a2maml.sim.ground import GroundMap
from a2maml.sim.raycast import Boxes, SensorRig, _compilable
from a2maml.testing import nested_leaves

pytestmark = pytest.mark.skipif(not kernels.numba_available(), reason="numba does not import here")

OUTPUTS = ("rgb", "cam_id", "points", "mask", "lidar_id")
F32 = dict(width=32, allow_nan=False, allow_infinity=False)


def same_bytes(a, b) -> bool:
    """dtype, shape and bits (-0.0 is not 0.0) equal."""
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


# ----------------------------------------------------------------------------------------------
@st.composite
def scenes(draw):
    """A rig, a ground map, boxes (some duplicated: exact ties) and agents (some inside boxes)."""
    H, W = draw(st.integers(1, 13)), draw(st.integers(1, 12))  # odd heights have a level row (tan 0)
    cam = CameraConfig(H, W, draw(st.floats(20.0, 150.0)))
    down = draw(st.sampled_from([-30.0, -25.0, -10.0, -2.5, 0.0]))
    up = draw(st.sampled_from([0.0, 2.5, 5.0, 15.0]))
    lid = LidarConfig(draw(st.integers(1, 6)), draw(st.integers(1, 12)), draw(st.floats(2.0, 130.0)), up, down)
    coord = st.floats(-30.0, 30.0, **F32)
    boxes = draw(st.lists(st.tuples(coord, coord, st.floats(-4.0, 4.0, **F32), st.floats(0.0625, 14.0, **F32),
                                    st.floats(0.0625, 6.0, **F32), st.floats(0.0625, 7.0, **F32),
                                    st.tuples(*[st.integers(0, 255)] * 3)), max_size=8))
    if boxes and draw(st.booleans()):
        boxes += draw(st.lists(st.sampled_from(boxes), min_size=1, max_size=3))  # exact duplicates
    B = len(boxes)
    f32 = np.float32
    cols = [np.array([b[k] for b in boxes], f32) for k in range(6)]
    colour = np.array([b[6] for b in boxes], f32).reshape(B, 3)
    A = draw(st.integers(1, 4))
    agents = []
    for _ in range(A):
        inside = B and draw(st.booleans())
        k = draw(st.integers(0, B - 1)) if B else -1
        x, y = (cols[0][k], cols[1][k]) if inside else (draw(coord), draw(coord))
        own = k if inside and draw(st.booleans()) else (draw(st.integers(-1, B - 1)) if B else -1)
        agents.append((x, y, draw(st.floats(-7.0, 7.0, **F32)), draw(st.floats(0.0, 5.0, **F32)),
                       draw(st.floats(0.0, 8.0, **F32)), own, draw(st.booleans()), draw(st.booleans())))
    ny, nx = draw(st.integers(1, 24)), draw(st.integers(1, 24))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    ground = GroundMap(rng.integers(0, 256, (ny, nx, 3)).astype(np.uint8), draw(st.floats(-40.0, 0.0)),
                       draw(st.floats(-40.0, 0.0)), draw(st.sampled_from([0.1, 0.25, 0.7, 2.0, 3.3])),
                       rng.integers(0, 256, 3).astype(f32))
    return cam, lid, Boxes(*cols, colour), agents, ground


def cast(rig, boxes, agents, ground):
    a = list(zip(*agents))
    f32 = np.float32
    return rig.cast(boxes, np.array(a[0], f32), np.array(a[1], f32), np.array(a[2], f32), np.array(a[3], f32),
                    np.array(a[4], f32), np.array(a[5], np.int64), np.array(a[6]), np.array(a[7]), ground)


@pytest.mark.filterwarnings("ignore:invalid value encountered")  # the reference's 0 / 0 of a sensor at z = 0
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(scenes())
def test_compiled_caster_equals_the_numpy_reference_on_random_scenes(scene):
    cam, lid, boxes, agents, ground = scene
    assert _compilable(boxes, ground, lid.max_range)  # the compiled path, not the fallback, is tested
    ref = cast(SensorRig(cam, lid, backend="numpy"), boxes, agents, ground)
    got = cast(SensorRig(cam, lid, backend="numba"), boxes, agents, ground)
    for k in OUTPUTS:
        assert same_bytes(got[k], ref[k]), k


def test_compiled_caster_on_empty_and_sensorless_scenes():
    cam, lid = CameraConfig(5, 4, 90.0), LidarConfig(3, 8, 40.0, 5.0, -25.0)
    ground = GroundMap(np.full((4, 4, 3), 90, np.uint8), -2.0, -2.0, 1.0, np.array([1, 2, 3], np.float32))
    no_boxes = Boxes(*[np.zeros(0, np.float32)] * 6, np.zeros((0, 3), np.float32))
    two = Boxes(*[np.array(v, np.float32) for v in ([5, -5], [0, 1], [0, 1], [4, 4], [2, 2], [1.5, 3])],
                np.full((2, 3), 100, np.float32))
    for boxes in (no_boxes, two):
        for agents in ([], [(0, 0, 0, 1.6, 1.7, -1, False, False)], [(0, 0, 0.3, 1.6, 1.7, -1, True, True)],
                       [(5, 0, 0, 1.6, 1.7, 0 if len(boxes.x) else -1, True, False)] * 2):
            rigs = [SensorRig(cam, lid, backend=b) for b in ("numpy", "numba")]
            if agents:
                ref, got = (cast(r, boxes, agents, ground) for r in rigs)
            else:
                e = np.zeros(0)
                ref, got = (r.cast(boxes, e, e, e, e, e, e.astype(int), e.astype(bool), e.astype(bool), ground)
                            for r in rigs)
            for k in OUTPUTS:
                assert same_bytes(got[k], ref[k]), (k, len(boxes.x), agents)


def test_inputs_outside_the_compiled_types_take_the_numpy_reference():
    """float64 boxes or a GroundMap origin that promotes: numpy's arithmetic differs, so the
    reference runs (and the answer is the reference's)."""
    cam, lid = CameraConfig(4, 4, 90.0), LidarConfig(2, 4, 40.0, 5.0, -25.0)
    box64 = Boxes(*[np.array([v], np.float64) for v in (6, 0, 0, 4, 2, 1.5)], np.full((1, 3), 9, np.float32))
    g64 = GroundMap(np.zeros((2, 2, 3), np.uint8), np.float64(-1.0), -1.0, 1.0, np.zeros(3, np.float32))
    g = GroundMap(np.zeros((2, 2, 3), np.uint8), -1.0, -1.0, 1.0, np.zeros(3, np.float32))
    box32 = Boxes(*[np.array([v], np.float32) for v in (6, 0, 0, 4, 2, 1.5)], np.full((1, 3), 9, np.float32))
    assert not _compilable(box64, g, 40.0) and not _compilable(box32, g64, 40.0)
    assert not _compilable(box32, g, np.float64(40.0)) and _compilable(box32, g, 40.0)
    agent = [(0, 0, 0, 1.6, 1.7, -1, True, True)]
    for boxes, ground in ((box64, g), (box32, g64)):
        ref, got = (cast(SensorRig(cam, lid, backend=b), boxes, agent, ground) for b in ("numpy", "numba"))
        assert all(same_bytes(got[k], ref[k]) for k in OUTPUTS)


# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["overtaking", "left_turn", "red_light"])
def test_both_backends_step_byte_identical_trails(name):
    """Golden trails: every observation and info array, the reward and the end flags, with the
    behaviour policy driving (braking, accelerating, sometimes colliding), 4 agents."""
    cfg = SimConfig(min_collaborators=3, max_collaborators=3, episode_length=24)
    sims = {b: make_sim(name, cfg, backend=b) for b in ("numpy", "numba")}
    frames = 0
    for seed in (0, 1, 2):
        drv = BehaviourPolicy(BehaviourConfig(), seed, cfg.episode_length)
        out = {b: s.reset(seed) for b, s in sims.items()}
        while True:
            (oa, ia), (ob, ib) = out["numpy"][-2:], out["numba"][-2:]
            for (k, va), (_, vb) in zip(nested_leaves({**oa, **ia}), nested_leaves({**ob, **ib})):
                assert (same_bytes(va, vb) if isinstance(va, np.ndarray)
                        else va == vb or (va != va and vb != vb)), (seed, k)
            assert out["numpy"][:-2] == out["numba"][:-2]  # reward, terminated, truncated
            if len(out["numpy"]) == 5 and (out["numpy"][1] or out["numpy"][2]):  # terminated or truncated
                break
            frames += 1
            act = drv.act(ia["frame"], ia["expert_brake"])
            out = {b: (lambda r: (r[1], r[2], r[3], r[0], r[4]))(s.step(act)) for b, s in sims.items()}
    assert frames >= 3 * 10


# ----------------------------------------------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(st.data())
def test_compiled_overlap_equals_boxes_overlap_any(data):
    m, n = data.draw(st.integers(1, 5)), data.draw(st.integers(1, 6))
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    shapes = data.draw(st.sampled_from([((n,), (m, n), (m, 1)), ((), (n,), ()), ((), (m,), (m,)),
                                        ((n,), (n,), ()), ((1,), (m, n), (m, n))]))
    sa_, sb_, sh = shapes
    scale = data.draw(st.sampled_from([1.0, 5.0, 30.0]))
    ta, tb = rng.uniform(-4, 4, sa_), rng.uniform(-4, 4, sb_)
    args = (rng.uniform(-scale, scale, sa_), rng.uniform(-scale, scale, sa_), np.cos(ta), np.sin(ta),
            float(rng.uniform(0.5, 6)), float(rng.uniform(0.3, 2)), rng.uniform(-scale, scale, sb_),
            rng.uniform(-scale, scale, sb_), np.cos(tb), np.sin(tb), rng.uniform(0.5, 8, sh), rng.uniform(0.3, 2, sh))
    want = bool(boxes_overlap(*args).any())
    for b in ("numpy", "numba"):
        with kernels.using(b):
            assert boxes_overlap_any(*args) is want


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_compiled_pose_equals_numpy(seed, inside):
    rng = np.random.default_rng(seed)
    table = PathTable([Path(np.cumsum(rng.uniform(-5, 5, (int(rng.integers(2, 8)), 2)), 0)) for _ in range(3)])
    idx = rng.integers(0, 3, (4, 7))
    s = rng.uniform(-10, 40, (4, 7))
    s[0, 0], s[0, 1] = 0.0, table.length[idx[0, 1]]  # the ends exactly
    if inside:
        s = np.clip(s, 0, table.length[idx])  # no extrapolation
    for shape in ((4, 7), (28,)):
        with kernels.using("numpy"):
            want = table.pose(idx.reshape(shape), s.reshape(shape))
        with kernels.using("numba"):
            got = table.pose(idx.reshape(shape), s.reshape(shape))
        for g, w in zip(got, want):
            assert same_bytes(g, w)


def test_compiled_nominal_speed_equals_numpy():
    rng = np.random.default_rng(0)
    for _ in range(200):
        args = (float(rng.uniform(-5, 50)), float(rng.uniform(0, 20)), float(rng.uniform(0, 20)),
                int(rng.integers(0, 80)), float(rng.choice([0.05, 0.1, 0.2])))
        with kernels.using("numpy"):
            want = nominal_s(*args)
        with kernels.using("numba"):
            got = nominal_s(*args)
        assert same_bytes(got, want), args


# ----------------------------------------------------------------------------------------------
def test_backend_switch(monkeypatch):
    cam, lid = CameraConfig(4, 4, 90.0), LidarConfig(2, 4, 40.0, 5.0, -25.0)
    monkeypatch.delenv(kernels.ENV_VAR, raising=False)
    assert SensorRig(cam, lid).backend == "numba" == make_sim("overtaking").backend
    monkeypatch.setenv(kernels.ENV_VAR, "numpy")
    assert SensorRig(cam, lid).backend == "numpy" == make_sim("overtaking").backend
    assert SensorRig(cam, lid, backend="numba").backend == "numba"  # the argument wins
    monkeypatch.setenv(kernels.ENV_VAR, "cuda")
    with pytest.raises(ValueError, match="A2MAML_SIM_BACKEND"):
        make_sim("overtaking")
    with kernels.using("numpy"):
        assert kernels.active() == "numpy"
        with kernels.using("numba"):
            assert kernels.active() == "numba"
        assert kernels.active() == "numpy"


def test_without_numba_the_simulator_warns_once_and_runs_the_reference(monkeypatch):
    monkeypatch.setattr(kernels, "_numba", None)
    monkeypatch.setattr(kernels, "_numba_error", "ModuleNotFoundError: No module named 'numba'")
    monkeypatch.setattr(kernels, "_warned", False)
    with pytest.warns(RuntimeWarning, match="numba does not import") as rec:
        sim = make_sim("red_light", SimConfig(episode_length=4))
        assert sim.backend == sim.rig.backend == "numpy"
    assert len(rec) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once: no second warning
        assert kernels.resolve_backend() == "numpy"
    obs, info = sim.reset(0)
    assert obs["agents"]["valid"][0] == 1


def test_a_kernel_compiles_without_a_writable_cache(monkeypatch):
    """numba refuses cache=True where no cache location is writable (a read-only install and home):
    the kernel then compiles for the process instead."""
    from numba.core import caching

    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl")
    monkeypatch.setattr(impl, "_locator_classes", [])
    monkeypatch.delenv("NUMBA_CACHE_LOCATOR_CLASSES", raising=False)

    def twice(x):
        return 2.0 * x

    with pytest.raises(RuntimeError, match="no locator"):  # what numba does with cache=True here
        kernels._numba.njit(cache=True)(twice)
    f = kernels._njit(twice)
    assert f(1.5) == 3.0 and isinstance(f._cache, caching.NullCache)
