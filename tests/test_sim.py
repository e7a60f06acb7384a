"""Tests of the built-in driving simulator (a2maml.sim)."""
from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run without install

from a2maml.sim import SCENARIOS, CameraConfig, LidarConfig, SimConfig, make_sim  # noqa: E402
from a2maml.sim.raycast import GROUND_ID, Boxes, SensorRig  # noqa: E402
from a2maml.sim.scenarios import check_config  # noqa: E402
from a2maml.testing import nested_leaves  # noqa: E402

NAMES = ["overtaking", "left_turn", "red_light"]
SMALL = dict(episode_length=8, camera=CameraConfig(16, 16), lidar=LidarConfig(8, 32))




def rollout(sim, seed, policy="expert"):
    obs, info = sim.reset(seed)
    frames = [(obs, info)]
    while True:
        a = info["expert_brake"] if policy == "expert" else policy
        obs, r, term, trunc, info = sim.step(a)
        frames.append((obs, info))
        if term or trunc:
            return frames, term


# ---------------------------------------------------------------------------------------
def test_determinism():
    for name in NAMES:
        a, b = make_sim(name, SimConfig(**SMALL)), make_sim(name, SimConfig(**SMALL))
        fa, _ = rollout(a, 7)
        fb, _ = rollout(b, 7)
        assert len(fa) == len(fb) == SMALL["episode_length"]
        for (oa, ia), (ob, ib) in zip(fa, fb):
            for (ka, va), (kb, vb) in zip(nested_leaves(oa), nested_leaves(ob)):
                assert ka == kb and np.array_equal(va, vb), (name, ka)
            assert ia["expert_brake"] == ib["expert_brake"]
            assert np.array_equal(ia["hazard_visible"], ib["hazard_visible"])
        oc, _ = a.reset(8)
        assert not np.array_equal(oc["agents"]["lidar"]["points"], fa[0][0]["agents"]["lidar"]["points"])


@pytest.mark.parametrize("name", NAMES)
def test_shapes_dtypes_and_padding(name):
    cap = SCENARIOS[name].capacity
    for k in range(1, cap + 1):
        for n_c in sorted({1, k}):
            cfg = SimConfig(min_collaborators=n_c, max_collaborators=k, **SMALL)
            sim = make_sim(name, cfg)
            obs, info = sim.reset(3)
            A, P = 1 + k, 8 * 32
            ag = obs["agents"]
            assert ag["rgb"]["pixels"].shape == (A, 3, 16, 16) and ag["rgb"]["pixels"].dtype == np.uint8
            assert ag["rgb"]["available"].shape == (A,) and ag["rgb"]["available"].dtype == np.int8
            assert ag["lidar"]["points"].shape == (A, P, 3) and ag["lidar"]["points"].dtype == np.float32
            assert ag["lidar"]["mask"].shape == (A, P) and ag["lidar"]["mask"].dtype == np.int8
            assert ag["lidar"]["available"].dtype == np.int8
            for key in ("valid", "in_range"):
                assert ag[key].shape == (A,) and ag[key].dtype == np.int8
            assert ag["pose"].shape == (A, 3) and ag["pose"].dtype == np.float32
            assert ag["speed"].shape == (A,) and ag["speed"].dtype == np.float32
            assert info["hazard_visible"].shape == (A, 2) and info["hazard_visible"].dtype == np.int8
            assert info["expert_brake"] in (0, 1) and isinstance(info["hazard_present"], bool)
            assert info["trail_seed"] == 3 and info["frame"] == 0
            nv = int(ag["valid"].sum())
            assert n_c + 1 <= nv <= A and ag["valid"][:nv].all()
            assert ag["in_range"][:nv].all()
            assert np.all(ag["pose"][0] == 0)
            # padded slots are all zeros
            for key, v in nested_leaves(obs):
                assert not np.any(v[nv:]), (key, nv)
            assert not np.any(info["hazard_visible"][nv:])
            # a missing modality is zeros
            for a in range(A):
                if not ag["rgb"]["available"][a]:
                    assert not ag["rgb"]["pixels"][a].any()
                if not ag["lidar"]["available"][a]:
                    assert not ag["lidar"]["mask"][a].any() and not ag["lidar"]["points"][a].any()
                else:
                    m = ag["lidar"]["mask"][a].astype(bool)
                    assert m.sum() > 0 and not ag["lidar"]["points"][a][~m].any()


def test_asymmetric_availability():
    cfg = SimConfig(min_collaborators=3, max_collaborators=3, **SMALL)
    for name in NAMES:
        sim = make_sim(name, cfg)
        rgb, lid = [], []
        for seed in range(25):
            obs, _ = sim.reset(seed)
            rgb.append(obs["agents"]["rgb"]["available"])
            lid.append(obs["agents"]["lidar"]["available"])
        rgb, lid = np.array(rgb), np.array(lid)
        assert rgb[:, 0].all() and lid[:, 0].all(), "the ego always has both sensors"
        c_rgb, c_lid = rgb[:, 1:], lid[:, 1:]
        assert (c_rgb | c_lid).all(), "no collaborator lacks both sensors"
        assert (c_rgb == 0).any() and (c_lid == 0).any()
        assert ((c_rgb == 1) & (c_lid == 1)).any()


def test_value_errors():
    with pytest.raises(ValueError, match="valid names.*left_turn"):
        make_sim("highway", SimConfig())
    bad = [
        (dict(min_collaborators=3, max_collaborators=2), "min_collaborators"),
        (dict(min_collaborators=-1), "min_collaborators"),
        (dict(max_collaborators=9), "capacity"),
        (dict(num_background=-2), "num_background"),
        (dict(hazard_prob=1.5), "hazard_prob"),
        (dict(p_missing_rgb=-0.1), "p_missing_rgb"),
        (dict(p_missing_rgb=0.7, p_missing_lidar=0.6), "p_missing_rgb"),
        (dict(camera=CameraConfig(0, 48)), "camera.height"),
        (dict(lidar=LidarConfig(max_range=0.0)), "lidar.max_range"),
        (dict(dt=0.0), "dt"),
        (dict(episode_length=0), "episode_length"),
        (dict(expert_knows="oracle"), "expert_knows"),
    ]
    for kw, field in bad:
        for name in NAMES:
            with pytest.raises(ValueError, match=field.replace(".", r"\.")):
                make_sim(name, SimConfig(**kw))
    with pytest.raises(ValueError, match="at most 4"):
        check_config("overtaking", SimConfig(max_collaborators=5))
    with pytest.raises(ValueError, match="unknown field"):
        SimConfig.from_dict({"num_collaborators": 3})


# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module", params=["fleet", "all"])
def expert_stats(request):
    """12 fixed trails per scenario driven by each kind of expert at default sizes."""
    out = {"knows": request.param}
    for name in NAMES:
        sim = make_sim(name, SimConfig(expert_knows=request.param))
        labels, occ, seen, coll, present = [], [], [], 0, []
        for seed in range(12):
            frames, term = rollout(sim, seed)
            coll += int(term)
            present.append(frames[0][1]["hazard_present"])
            for _, info in frames:
                labels.append(info["expert_brake"])
                v = info["hazard_visible"]
                occ.append(bool(v[0].sum() == 0 and v[1:].sum() > 0))
                seen.append(bool(v.sum() > 0))
        labels = np.array(labels)
        out[name] = dict(labels=labels, occ=np.array(occ), seen=np.array(seen), collisions=coll,
                         present=np.array(present))
    return out


@pytest.mark.parametrize("name", NAMES)
def test_expert_never_collides(expert_stats, name):
    """The omniscient expert never collides; the fleet-grounded one only when no
    connected sensor saw the hazard in time, which is rare (generation skips those trails)."""
    limit = 0 if expert_stats["knows"] == "all" else 1
    assert expert_stats[name]["collisions"] <= limit


def test_fleet_expert_ignores_what_no_connected_sensor_has_seen(monkeypatch):
    """With nothing ever seen the fleet-grounded expert never brakes; the omniscient one does."""
    from a2maml.sim.simulator import Simulator

    brakes = {}
    for knows in ("all", "fleet"):
        sim = make_sim("red_light", SimConfig(expert_knows=knows, **SMALL))
        if knows == "fleet":
            monkeypatch.setattr(Simulator, "_sensor_hits", staticmethod(lambda r, n, b: np.zeros((n, 2, b), bool)))
        brakes[knows] = sum(info["expert_brake"] for seed in range(6) for _, info in rollout(sim, seed)[0])
    assert brakes["all"] > 0 and brakes["fleet"] == 0


@pytest.mark.parametrize("expert_stats", ["fleet"], indirect=True)  # only the fleet case applies: never skipped
def test_fleet_expert_reacts_to_less_unseen_hazard_than_the_omniscient_one(expert_stats):
    """Its brake frames are ones where somebody sees the hazard more often (the point of it)."""
    assert expert_stats["knows"] == "fleet"
    alls = {}
    for name in NAMES:
        sim = make_sim(name, SimConfig(expert_knows="all"))
        nobody = []
        for seed in range(12):
            for _, info in rollout(sim, seed)[0]:
                if info["expert_brake"]:
                    nobody.append(info["hazard_visible"].sum() == 0)
        alls[name] = np.mean(nobody)
    fleet = {n: np.mean([not o for o, l in zip(expert_stats[n]["seen"], expert_stats[n]["labels"]) if l])
             for n in NAMES}
    assert sum(fleet.values()) < sum(alls.values()), (fleet, alls)


@pytest.mark.parametrize("name", NAMES)
def test_both_labels_occur(expert_stats, name):
    lab = expert_stats[name]["labels"]
    assert 0.05 < lab.mean() < 0.95
    p = expert_stats[name]["present"]
    assert p.any() and not p.all()


@pytest.mark.parametrize("name", NAMES)
def test_occlusion_collaboration_pays(expert_stats, name):
    """Among expert-brake frames, the hazard is often seen by no ego sensor but by a collaborator."""
    s = expert_stats[name]
    frac = s["occ"][s["labels"] == 1].mean()
    assert frac >= 0.30, f"{name}: occluded-but-collaborator-visible fraction {frac:.2f}"


def test_braking_without_expert_collides_sometimes():
    """Driving blindly (never braking) hits the hazard in some trails: the labels matter."""
    hits = 0
    for name in NAMES:
        sim = make_sim(name, SimConfig(episode_length=60, camera=CameraConfig(8, 8), lidar=LidarConfig(2, 8)))
        for seed in range(4):
            _, term = rollout(sim, seed, policy=0)
            hits += int(term)
    assert hits > 0


# ---------------------------------------------------------------------------------------
def _box(x, y, L, W, H, yaw=0.0):
    f = np.float32
    return [f(x), f(y), f(yaw), f(L), f(W), f(H)]


def _boxes(*bs):
    a = np.array(bs, np.float32).T if bs else np.zeros((6, 0), np.float32)
    col = np.tile(np.array([[200, 50, 50]], np.float32), (a.shape[1], 1))
    return Boxes(a[0], a[1], a[2], a[3], a[4], a[5], col)


def _cast(rig, boxes, own=-1):
    from a2maml.sim.scenarios import SCENARIOS as S
    g = S["overtaking"]().ground()
    z = np.zeros(1, np.float32)
    return rig.cast(boxes, z, z, z, np.array([1.6], np.float32), np.array([1.7], np.float32),
                    np.array([own]), np.array([True]), np.array([True]), g)


def test_raycast_geometry():
    cam, lid = CameraConfig(65, 65, 90.0), LidarConfig(16, 64, 60.0, 5.0, -25.0)
    rig = SensorRig(cam, lid)
    # a 3 m tall box whose near face is 20 m straight ahead
    r = _cast(rig, _boxes(_box(22.5, 0.0, 5.0, 3.0, 3.0)))
    el = np.linspace(-25, 5, 16)
    ch = int(np.argmin(np.abs(el + 1)))  # the -1 deg channel
    p = r["points"][0].reshape(16, 64, 3)[ch, 0]  # azimuth 0 = straight ahead
    assert r["mask"][0].reshape(16, 64)[ch, 0] == 1
    np.testing.assert_allclose(p[0], 20.0, atol=1e-3)
    np.testing.assert_allclose(p[1], 0.0, atol=1e-3)
    np.testing.assert_allclose(p[2], -20.0 * np.tan(np.deg2rad(1.0)), atol=1e-3)
    assert r["lidar_id"][0].reshape(16, 64)[ch, 0] == 0
    assert r["cam_id"][0, 32, 32] == 0  # centre pixel sees the box
    # ground returns: lowest channel hits z = -1.7 in the sensor frame at 1.7/tan(25deg) ahead-behind
    g = r["points"][0].reshape(16, 64, 3)[0, 32]  # azimuth 180 deg: behind, nothing there
    assert r["lidar_id"][0].reshape(16, 64)[0, 32] == GROUND_ID
    np.testing.assert_allclose(g[2], -1.7, atol=1e-4)
    np.testing.assert_allclose(np.hypot(g[0], g[1]), 1.7 / np.tan(np.deg2rad(25)), rtol=1e-4)
    # occlusion: a low car 27 m ahead is hidden by a truck-sized box, visible without it
    car = _box(27.0, 0.0, 4.5, 2.0, 1.5)
    hidden = _cast(rig, _boxes(_box(12.5, 0.0, 5.0, 3.0, 3.0), car))
    assert (hidden["lidar_id"][0] == 1).sum() == 0 and (hidden["cam_id"][0] == 1).sum() == 0
    seen = _cast(rig, _boxes(car))
    assert (seen["lidar_id"][0] == 0).sum() >= 1 and (seen["cam_id"][0] == 0).sum() >= 2
    # a sensor never sees its own body
    own = _cast(rig, _boxes(_box(0.0, 0.0, 4.5, 1.8, 1.5)), own=0)
    assert (own["lidar_id"][0] == 0).sum() == 0 and (own["cam_id"][0] == 0).sum() == 0
    # a box 10 m to the left is hit by the azimuth-90 ray at 10 m - half width
    side = _cast(rig, _boxes(_box(0.0, 10.0, 6.0, 2.0, 3.0)))
    q = side["points"][0].reshape(16, 64, 3)[ch, 16]
    np.testing.assert_allclose(q[:2], [0.0, 9.0], atol=1e-3)


def test_sim_lidar_in_sensor_frame_and_render():
    import matplotlib
    matplotlib.use("Agg")
    from a2maml.sim.viz import plot_frame

    sim = make_sim("red_light", SimConfig(**SMALL))
    obs, info = sim.reset(0)
    pts, m = obs["agents"]["lidar"]["points"][0], obs["agents"]["lidar"]["mask"][0].astype(bool)
    lowest = pts[m][:, 2].min()
    assert -2.2 < lowest < -1.5  # ground returns sit one roof height below the sensor
    img = sim.render_topdown(size_px=128)
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8 and img.std() > 5
    fig = plot_frame(obs, info, img, title="t")
    assert fig.axes


def test_pose_moves_lidar_returns_into_the_ego_frame():
    """("agents", "pose") and the sensor-frame returns agree: the encoder's ego-frame
    alignment (modalities.lidar.to_ego_frame) lands a collaborator's returns where the world has them."""
    import torch

    from a2maml.models.stages import to_ego_frame

    sim = make_sim("left_turn", SimConfig(**SMALL))
    obs, _ = sim.reset(3)
    x, y, yaw = sim.poses()
    ag = sim.agents
    a = obs["agents"]
    i = 1  # every trail has at least one collaborator
    pts = a["lidar"]["points"][i][a["lidar"]["mask"][i].astype(bool)]
    assert len(pts) > 10
    ci, si = np.cos(yaw[ag[i]]), np.sin(yaw[ag[i]])
    wx = ci * pts[:, 0] - si * pts[:, 1] + x[ag[i]]
    wy = si * pts[:, 0] + ci * pts[:, 1] + y[ag[i]]
    c0, s0 = np.cos(yaw[ag[0]]), np.sin(yaw[ag[0]])
    ex, ey = c0 * (wx - x[ag[0]]) + s0 * (wy - y[ag[0]]), -s0 * (wx - x[ag[0]]) + c0 * (wy - y[ag[0]])
    got = to_ego_frame(torch.tensor(pts)[None], torch.tensor(a["pose"][i])[None])[0].numpy()
    np.testing.assert_allclose(got[:, 0], ex, atol=1e-2)
    np.testing.assert_allclose(got[:, 1], ey, atol=1e-2)
    np.testing.assert_allclose(got[:, 2], pts[:, 2])


def test_label_stats_cli_prints_one_row_per_scenario(capsys):
    from a2maml.sim.labelstats import COLUMNS, main

    main(["--train-trails", "2", "--test-trails", "2", "--meta-trails", "8"])
    out = capsys.readouterr().out
    rows = [ln for ln in out.splitlines() if ln.startswith("| ") and "---" not in ln]
    assert len(rows) == 1 + len(NAMES)
    assert all(len(r.split("|")) == len(COLUMNS) + 3 for r in rows)


def test_label_stats_cli_sets_simulator_fields_and_picks_scenarios(capsys):
    """``--set`` changes a (nested) SimConfig field for the rows, typed; ``--scenarios`` picks rows;
    a misspelt field is a clear error naming it (docs/simulator.md's LiDAR field-of-view table)."""
    from a2maml.sim.config import SimConfig
    from a2maml.sim.labelstats import _with_field, main

    cfg = _with_field(SimConfig(), "lidar.fov_down_deg=-10")
    assert isinstance(cfg, SimConfig) and cfg.lidar.fov_down_deg == -10.0 and cfg.lidar.channels == 16
    assert _with_field(cfg, "lookout=true").lookout is True
    for bad in ("lidar.fov=3", "lidar.channels=many", "lookout"):
        with pytest.raises(SystemExit, match="--set"):
            _with_field(cfg, bad)
    main(["--train-trails", "2", "--test-trails", "2", "--meta-trails", "8", "--scenarios", "left_turn",
          "--set", "lidar.fov_down_deg=-10"])
    rows = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| ") and "---" not in ln]
    assert len(rows) == 2 and rows[1].startswith("| left_turn |")


def test_hazard_pose_features_are_the_hazard_in_the_ego_frame():
    """The ceiling column of labelstats reads the hazard's pose relative to the ego: rotation
    and translation by hand against the world poses; zeros (but the ego's speed) without one."""
    from a2maml.sim.labelstats import hazard_pose_features

    sim, seen = make_sim("overtaking"), set()
    for seed in range(12):
        sim.reset(seed)
        f = hazard_pose_features(sim)
        assert f[5] == pytest.approx(sim.v[0] / 10.0) and f[6] == pytest.approx(sim.zone_distance() / 50.0)
        h = sim.trail.hazard
        if h < 0:
            assert not f[:5].any()
            seen.add("none")
            continue
        x, y, yaw = sim.poses()
        assert f[0] == 1.0
        assert np.hypot(f[1], f[2]) * 50 == pytest.approx(np.hypot(x[h] - x[0], y[h] - y[0]), rel=1e-5)
        ahead = np.cos(yaw[0]) * (x[h] - x[0]) + np.sin(yaw[0]) * (y[h] - y[0])
        assert f[1] * 50 == pytest.approx(ahead, rel=1e-5, abs=1e-4)
        assert f[3] == pytest.approx(np.cos(yaw[h] - yaw[0]), abs=1e-6)  # oncoming: about -1
        seen.add("hazard")
    assert seen == {"none", "hazard"}


# --- a benchmark that needs the sensors -----------------------------------------------
def _collaborators(trail):
    return [(a.kind, a.s0, a.speed, a.length, a.has_rgb, a.has_lidar, a.path.pose(np.array([a.s0]))[0][0])
            for a in (trail.actors[i] for i in trail.collaborators)]


@pytest.mark.parametrize("name", NAMES)
def test_collaborators_do_not_depend_on_the_hazard_mode(name):
    """The same random stream with the hazard mode forced to each of the three values gives
    the same collaborators (kind, place, speed, sensors), and only the conflict mode a
    conflicting hazard: a collaborator's pose and speed cannot give the hazard away."""
    from a2maml.sim.scenarios import HAZARD_MODES

    scenario, cfg = SCENARIOS[name](), SimConfig()
    present = {m: 0 for m in HAZARD_MODES}
    for seed in range(25):
        trails = {m: scenario.sample(np.random.default_rng(seed), cfg, mode=m) for m in HAZARD_MODES}
        assert _collaborators(trails["conflict"]) == _collaborators(trails["harmless"]) == _collaborators(trails["none"])
        for m, t in trails.items():
            present[m] += int(t.hazard_present)
    assert present["conflict"] >= 23 and present["harmless"] == 0 and present["none"] == 0
    with pytest.raises(ValueError, match="hazard mode"):
        scenario.sample(np.random.default_rng(0), cfg, mode="sometimes")


def test_the_left_turn_lookout_is_placed_up_the_road_and_does_not_know_the_hazard():
    """sim.lookout=true adds a slot (a slow northbound car 35-80 m north of the box, which sees
    the hazard's hidden approach): it is filled in some trails, never depends on the hazard mode,
    and off (the default) every trail is the one drawn before the option existed."""
    from a2maml.sim.scenarios import HAZARD_MODES

    scenario, on = SCENARIOS["left_turn"](), SimConfig(lookout=True)
    placed = 0
    for seed in range(25):
        trails = {m: scenario.sample(np.random.default_rng(seed), on, mode=m) for m in HAZARD_MODES}
        assert _collaborators(trails["conflict"]) == _collaborators(trails["harmless"]) == _collaborators(trails["none"])
        for kind, s0, speed, length, rgb, lidar, x in _collaborators(trails["none"]):
            if abs(x - 1.75) < 0.1 and s0 > scenario.R + 30.0:
                placed += 1
                assert 1.0 <= speed <= 4.0
    assert 3 <= placed <= 22, placed
    off = scenario.sample(np.random.default_rng(3), SimConfig(), mode="conflict")
    assert all(not (abs(c[6] - 1.75) < 0.1 and c[1] > scenario.R + 30.0) for c in _collaborators(off))
    with pytest.raises(ValueError, match="lookout"):
        SimConfig(lookout="yes").validate()


def test_the_left_turn_lookout_always_fills_a_place_in_every_trail_whatever_the_hazard():
    """sim.lookout_always=true puts the lookout first: every trail has it, the trail's other
    collaborators still come from the random slots, and nothing depends on the hazard mode."""
    from a2maml.sim.scenarios import HAZARD_MODES

    scenario, cfg = SCENARIOS["left_turn"](), SimConfig(lookout=True, lookout_always=True)
    counts = set()
    for seed in range(12):
        trails = {m: scenario.sample(np.random.default_rng(seed), cfg, mode=m) for m in HAZARD_MODES}
        collabs = _collaborators(trails["none"])
        assert _collaborators(trails["conflict"]) == _collaborators(trails["harmless"]) == collabs
        lookouts = [c for c in collabs if abs(c[6] - 1.75) < 0.1 and c[1] > scenario.R + 30.0]
        assert len(lookouts) == 1, (seed, collabs)
        counts.add(len(collabs))
    assert len(counts) > 1  # the number of collaborators is still drawn
    with pytest.raises(ValueError, match="lookout_always"):
        SimConfig(lookout_always=True).validate()


@pytest.mark.parametrize("name", NAMES)
def test_collaborator_metadata_does_not_predict_the_hazard(name):
    """Statistical check over many trails (the benchmark requires <= 0.6; 0.57 leaves room for the
    noise of 200 + 200 trails): a classifier of hazard_present from the collaborators'
    broadcast metadata, fit on some trails, scores no better than chance on others."""
    from a2maml.sim.labelstats import metadata_hazard_auroc

    assert metadata_hazard_auroc(name, SimConfig(), n_train=200, n_test=200) <= 0.57


def test_speed_alone_does_not_rank_the_labels():
    """Behaviour-policy data: the ego's speed is no proxy for the label (the benchmark requires <= 0.65,
    here 0.62 on 16 trails per scenario), while the expert driving every trail makes it one."""
    from a2maml.sim.labelstats import auroc, roll

    for name in NAMES:
        r = roll(name, SimConfig(), range(16))
        assert auroc(r["speed"], r["label"], direction_free=True) <= 0.62, name
    expert = SimConfig()
    expert.behaviour.expert_share = 1.0
    r = roll("overtaking", expert, range(16))
    assert auroc(r["speed"], r["label"], direction_free=True) > 0.7


def test_behaviour_policy_is_deterministic_for_a_seed():
    from a2maml.sim.behaviour import BehaviourConfig, BehaviourPolicy

    cfg = BehaviourConfig(expert_share=0.0, brake_prob=0.5, segment_min=2, segment_max=4)
    a, b, c = BehaviourPolicy(cfg, 7, 40), BehaviourPolicy(cfg, 7, 40), BehaviourPolicy(cfg, 8, 40)
    assert np.array_equal(a.schedule, b.schedule) and not np.array_equal(a.schedule, c.schedule)
    assert [a.act(t, 1 - a.schedule[t]) for t in range(40)] == a.schedule.tolist()  # ignores the expert
    runs = np.diff(np.flatnonzero(np.diff(np.r_[-1, a.schedule, -1]) != 0))
    assert runs[:-1].min() >= 2  # segments of at least segment_min frames (the last one is cut)
    drives = [BehaviourPolicy(BehaviourConfig(expert_share=0.3), s, 40).expert_drives for s in range(400)]
    assert 0.24 < np.mean(drives) < 0.36
    always = BehaviourPolicy(BehaviourConfig(expert_share=1.0), 3, 40)
    assert always.expert_drives and [always.act(t, t % 2) for t in range(6)] == [0, 1, 0, 1, 0, 1]
    for bad in (dict(expert_share=1.5), dict(segment_min=0), dict(segment_min=5, segment_max=4)):
        with pytest.raises(ValueError, match="behaviour"):
            SimConfig(behaviour=BehaviourConfig(**bad)).validate()


@pytest.mark.parametrize("name", NAMES)
def test_later_starts_put_the_onset_inside_the_trail(name):
    """start_extra=13: the ego starts far enough from the conflict zone that the expert is not
    braking at frame 0 (at most 1 of 16 trails); the default starts closer, and more trails
    brake from frame 0 (the trade-off of docs/simulator.md)."""
    from a2maml.sim.labelstats import roll

    far = roll(name, SimConfig(start_extra=13.0), range(16))
    near = roll(name, SimConfig(), range(16))
    assert far["label"][far["frame"] == 0].sum() <= 1
    assert near["label"][near["frame"] == 0].sum() >= far["label"][far["frame"] == 0].sum()


def test_the_docs_pictures_show_the_current_simulator():
    """docs/images/manifest.json hashes the data each picture draws (trainers/render.py); a
    simulator change that moves what they show fails here until they are regenerated with the
    command the manifest names."""
    import json
    from pathlib import Path

    from trainers.render import MANIFEST, scene, scene_digest

    manifest = json.loads((Path(__file__).resolve().parents[1] / "docs" / "images" / MANIFEST).read_text())
    stale = [name for name, digest in manifest["scenes"].items()
             if scene_digest(*scene(name, manifest["frame"], manifest["seed"])) != digest]
    assert not stale, f"docs/images is stale for {stale}: run `{manifest['command']}`"
    from a2maml.sim import SCENARIOS

    assert set(manifest["scenes"]) == set(SCENARIOS)


def test_the_scenario_registry_is_the_one_source_of_names_ids_titles_and_env_ids():
    from a2maml.data.generate import SCENARIO_IDS
    from a2maml.sim.env import ENV_IDS
    from a2maml.sim.scenarios import Scenario, register_scenario, scenario_class
    from trainers.report.paper import SCENARIO_TITLES

    assert list(SCENARIOS) == ["overtaking", "left_turn", "red_light"]  # the tables' column order
    assert SCENARIO_IDS == {"overtaking": 0, "left_turn": 1, "red_light": 2}  # ids stored in every dataset
    assert {ENV_IDS[cls.env_id] for cls in SCENARIOS.values()} == set(SCENARIOS)
    assert SCENARIO_TITLES["red_light"] == "Red Light Violation"
    assert all(cls.name == name and cls.start[0] < cls.start[1] for name, cls in SCENARIOS.items())
    with pytest.raises(ValueError, match="unknown scenario 'roundabout'.*left_turn"):
        scenario_class("roundabout")
    with pytest.raises(ValueError, match="unknown scenario"):
        make_sim("roundabout")

    class Clash(Scenario):
        name, id = "clash", 1
    with pytest.raises(ValueError, match="id 1 already belongs to 'left_turn'"):
        register_scenario(Clash)
    assert "clash" not in SCENARIOS
