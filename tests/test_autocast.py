"""AutoCastSim recordings -> data contract (a2maml.data.autocast, trainers.convert_autocast), end to end.

Samples are written in tmp_path in the AutoCastSim / Coopernaut layout
(docs/autocast.md): CARLA frame ids from 11129, string actor ids with the ego
inside ``other_actors``, collaborator RGB missing (stock logs), one actor out
of range, one without any sensor folder.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from a2maml import contract as C
from a2maml.data import autocast as AC
from a2maml.data.storage import open_dataset
from trainers.convert_autocast import compose

REPO = Path(__file__).resolve().parents[1]
EGO, NEAR, MID, FAR, DARK = 101, 303, 202, 404, 505  # DARK: no sensor folder (not connected)
EXTENT_Z = 0.75  # roof mount at 2 * 0.75 + 0.5 = 2.0 m
# a LiDAR return of collaborator MID, logged in its CARLA sensor frame with z negated:
# 5.25 m ahead, 2.25 m to its right, 0.75 m below the sensor (1.25 m above the ground)
MID_POINT_LOGGED = (5.25, 2.25, 0.75)
MID_POINT_OWN = (5.25, -2.25, 1.25)  # the same point in the contract frame of MID (x fwd, y left, z up)
COLOURS = {EGO: (200, 30, 10)}


def tf(x, y, yaw, z=0.3):
    return {"x": x, "y": y, "z": z, "roll": 0.0, "pitch": 0.0, "yaw": yaw}


# CARLA world poses. The ego faces +y_world (yaw 90); in the ego frame NEAR is 10 m to the right,
# MID 30 m ahead facing the ego's right, FAR 200 m ahead, DARK 5 m ahead (but not connected).
WORLD = {EGO: tf(10, 20, 90), NEAR: tf(0, 20, 90), MID: tf(10, 50, 180), FAR: tf(10, 220, 0), DARK: tf(10, 25, 90)}
EXPECTED_POSE = {NEAR: (0.0, -10.0, 0.0), MID: (30.0, 0.0, -math.pi / 2)}
SENSORS = {EGO: ("RGB", "Left", "Right", "LIDAR", "LIDARFused", "LIDARIndex"), NEAR: ("LIDAR",),
           MID: ("LIDAR",), FAR: ("LIDAR",), 999: ("LIDAR",)}  # 999: a walker (not a vehicle) 2 m ahead


def cloud(actor: int, frame: int, n: int = 24) -> np.ndarray:
    rng = np.random.default_rng([actor, frame])
    pts = np.stack([rng.uniform(-30, 30, n), rng.uniform(-30, 30, n), rng.uniform(-0.4, 1.6, n)], 1)
    if actor == MID:
        pts[0] = MID_POINT_LOGGED
    return pts.astype(np.float32)


def measurement(frame: int, brake: float) -> dict:
    actors = {}
    for actor, t in WORLD.items():
        actors[str(actor)] = {
            "type": "vehicle.tesla.model3", "transform": t, "velocity": float(actor % 7),
            "velocity_vec": {"x": 0.0, "y": float(actor % 7), "z": 0.0},
            "bounding_box": {"loc_x": 0, "loc_y": 0, "loc_z": EXTENT_Z, "extent_x": 2.3, "extent_y": 1.0,
                             "extent_z": EXTENT_Z},
            "brake": 0.0, "throttle": 0.5, "steer": 0.0,
        }
    actors["999"] = {"type": "walker.pedestrian.0001", "transform": tf(10, 22, 0), "velocity": 1.0,
                     "bounding_box": {"extent_z": 0.9}}
    return {"ego_vehicle_id": EGO, "brake": brake, "throttle": 0.0 if brake else 0.6, "steer": 0.01,
            "target_road_option": "RoadOption.LANEFOLLOW", "ego_velocity": {"vx": 0.0, "vy": 3.0, "vz": 0.0},
            "ego_vehicle_transform": WORLD[EGO], "other_actors": actors}


def write_episode(root: Path, split: str, trace: int, frames: list[int], brakes: list[float]) -> Path:
    ep = root / split / str(trace) / f"episode_{trace:05d}"
    (ep / "measurements").mkdir(parents=True)
    (ep / "config.json").write_text(json.dumps({"scenario": "overtaking", "trace": trace}))
    for actor, names in SENSORS.items():
        for name in names:
            (ep / f"{actor}_{name}").mkdir()
    for frame, brake in zip(frames, brakes):
        (ep / "measurements" / f"{frame:05d}.json").write_text(json.dumps(measurement(frame, brake)))
        for actor, names in SENSORS.items():
            if "LIDAR" in names:
                np.save(ep / f"{actor}_LIDAR" / f"{frame:05d}.npy", cloud(actor, frame))
            if "LIDARFused" in names:
                np.save(ep / f"{actor}_LIDARFused" / f"{frame:05d}.npy", cloud(actor + 1, frame))
            for cam in ("RGB", "Left", "Right"):
                if cam in names:
                    colour = COLOURS[actor] if cam == "RGB" else (0, 255, 0)
                    Image.new("RGB", (40, 30), colour).save(ep / f"{actor}_{cam}" / f"{frame:05d}.png")
    return ep


EPISODES = {("Train", 3): ([11129, 11130, 11131], [0.0, 0.7, 1.0]),
            ("Train", 7): ([20500, 20501], [0.0, 0.0]),
            ("Val", 12): ([31000, 31001, 31002], [1.0, 0.0, 0.05])}


@pytest.fixture
def recordings(tmp_path):
    root = tmp_path / "AutoCastSim"
    for (split, trace), (frames, brakes) in EPISODES.items():
        write_episode(root, split, trace, frames, brakes)
    return root


def cfg_for(root, out, *overrides):
    return AC.as_config(compose([f"root={root}", f"out={out}", "image_size=[16,16]", "lidar.npoints=32",
                                 "progress=false", "chunk_frames=2", *overrides]))


# ------------------------------------------------------------------------------- geometry, preprocessing
def test_carla_left_handed_pose_maps_to_right_handed_ego_frame():
    for actor, (x, y, yaw) in EXPECTED_POSE.items():
        got = AC.contract_pose(AC.relative_matrix(WORLD[EGO], WORLD[actor]))
        np.testing.assert_allclose(got, (x, y, yaw), atol=1e-9)
    # general yaw: CARLA (x fwd, y right) -> ours (x fwd, y left): y and yaw change sign
    ego, other = tf(3.0, -4.0, 37.0, z=1.0), tf(-8.0, 6.0, -120.0, z=5.0)
    dx, dy, ye = -11.0, 10.0, math.radians(37.0)
    x_c, y_c = math.cos(ye) * dx + math.sin(ye) * dy, -math.sin(ye) * dx + math.cos(ye) * dy
    yaw = -math.radians(-120.0 - 37.0)
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(AC.contract_pose(AC.relative_matrix(ego, other)), (x_c, -y_c, yaw), atol=1e-9)


def _lp(**kw):
    lp = AC.as_config(compose(["root=r", "out=o"])).lidar
    for k, v in kw.items():
        setattr(lp, k, v)
    return lp


def test_lidar_preprocessing_follows_coopernaut_and_lands_in_contract_frame():
    raw = np.array([MID_POINT_LOGGED,
                    (5.3, 2.3, 0.7),  # same 0.5 m voxel as the first: merged
                    (1.0, 1.0, 1.9),  # 0.1 m above the ground: cropped (z range)
                    (100.0, 0.0, 0.0),  # beyond 70 m: cropped
                    (-3.1, -8.2, -0.2)], np.float32)  # 2.2 m above ground, 3.1 m behind, 8.2 m left
    pts, mask, dropped = AC.preprocess_lidar(raw, EXTENT_Z, _lp(npoints=8), np.random.default_rng(0))
    assert pts.dtype == np.float32 and pts.shape == (8, 3) and mask.tolist() == [True] * 2 + [False] * 6
    assert dropped == 0 and (pts[~mask] == 0).all()
    got = {tuple(np.round(p, 4)) for p in pts[mask]}
    assert got == {MID_POINT_OWN, (-3.25, 8.25, 2.25)}  # voxel centres, x fwd, y left, z above ground


def test_lidar_subsample_pad_modes_and_seeded_determinism():
    raw = cloud(MID, 11129, n=200)
    a = AC.preprocess_lidar(raw, EXTENT_Z, _lp(npoints=16), np.random.default_rng([0, 1]))
    b = AC.preprocess_lidar(raw, EXTENT_Z, _lp(npoints=16), np.random.default_rng([0, 1]))
    c = AC.preprocess_lidar(raw, EXTENT_Z, _lp(npoints=16), np.random.default_rng([0, 2]))
    assert a[1].all() and np.array_equal(a[0], b[0]) and not np.array_equal(a[0], c[0])
    rep, mask, _ = AC.preprocess_lidar(raw[:3], EXTENT_Z, _lp(npoints=16, pad="repeat"), np.random.default_rng(0))
    assert mask.all() and len({tuple(p) for p in rep}) <= 3  # Coopernaut's duplicates
    bad = raw.copy()
    bad[5, 1] = np.nan
    with pytest.raises(AC.AutocastError, match="NaN"):
        AC.preprocess_lidar(bad, EXTENT_Z, _lp(npoints=16), np.random.default_rng(0))
    _, _, dropped = AC.preprocess_lidar(bad, EXTENT_Z, _lp(npoints=16, nonfinite="drop"), np.random.default_rng(0))
    assert dropped == 1


# ------------------------------------------------------------------------------- conversion end to end
def _rot(yaw):
    return np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])


def test_conversion_end_to_end_values(recordings, tmp_path):
    out = tmp_path / "converted"
    stale = tmp_path / "converted.partial-999999999"  # staging of a crashed assembly (no such pid)
    stale.mkdir()
    meta = AC.convert(cfg_for(recordings, out))
    assert not stale.exists()
    data = open_dataset(out)
    assert sorted(data) == ["test", "train"]
    tr, te = data["train"], data["test"]
    assert tr.batch_size[0] == 5 and te.batch_size[0] == 3 and tr[C.AGENTS].batch_size[1] == 4
    assert tr[C.FRAME_ID].tolist() == [11129, 11130, 11131, 20500, 20501]
    assert tr[C.TRAIL_ID].tolist() == [3, 3, 3, 7, 7] and te[C.TRAIL_ID].tolist() == [12] * 3
    assert tr[C.INDEX].tolist() == list(range(5)) and te[C.INDEX].tolist() == list(range(3))
    assert tr[C.LABEL].tolist() == [0.0, 1.0, 1.0, 0.0, 0.0] and te[C.LABEL].tolist() == [1.0, 0.0, 1.0]
    assert tr[C.LABEL].dtype == torch.float32 and tr[C.HAZARD_PRESENT].tolist() == [False, True, True, False, False]
    assert (tr[C.SCENARIO_ID] == -1).all()
    # slots: ego, NEAR (10 m), MID (30 m); FAR (200 m) out of range, DARK (5 m) has no sensor folder, walker
    assert tr[C.VALID].tolist() == [[True, True, True, False]] * 5
    assert torch.equal(tr[C.IN_RANGE], tr[C.VALID])
    pose = tr[C.POSE][0]
    assert pose.dtype == torch.float32
    torch.testing.assert_close(pose[0], torch.zeros(3))
    torch.testing.assert_close(pose[1], torch.tensor(EXPECTED_POSE[NEAR], dtype=torch.float32))
    torch.testing.assert_close(pose[2], torch.tensor(EXPECTED_POSE[MID], dtype=torch.float32))
    assert (tr[C.POSE][:, 3] == 0).all()
    torch.testing.assert_close(tr[C.SPEED][0, :3], torch.tensor([EGO % 7, NEAR % 7, MID % 7], dtype=torch.float32))
    # modalities: RGB only for the ego (stock logs), LiDAR for every connected vehicle
    assert tr[C.RGB_AVAILABLE].tolist() == [[True, False, False, False]] * 5
    assert tr[C.LIDAR_AVAILABLE].tolist() == [[True, True, True, False]] * 5
    pix = tr[C.RGB_PIXELS]
    assert pix.dtype == torch.uint8 and pix.shape == (5, 4, 3, 16, 16)
    assert pix[:, 0].reshape(5, 3, -1).float().mean(-1).round().tolist() == [list(COLOURS[EGO])] * 5
    assert (pix[:, 1:] == 0).all()
    mask, pts = tr[C.LIDAR_MASK], tr[C.LIDAR_POINTS]
    assert mask.dtype == torch.bool and pts.dtype == torch.float32 and pts.shape == (5, 4, 32, 3)
    assert not mask[:, 3].any() and (pts[~mask] == 0).all()
    # the known return of MID: its own frame, then its pose into the ego frame
    own = pts[0, 2][mask[0, 2]].numpy()
    hit = np.abs(own - np.array(MID_POINT_OWN)).max(1) < 1e-5
    assert hit.sum() == 1
    x, y, yaw = pose[2].double().numpy()
    ego_xy = _rot(yaw) @ np.array(MID_POINT_OWN[:2]) + (x, y)
    # independently: the point in CARLA world coordinates, seen from the ego (y mirrored)
    mid_world = np.array([10, 50]) + 5.25 * np.array([-1, 0]) + 2.25 * np.array([0, -1])  # MID faces -x, right=-y
    d = mid_world - np.array([10, 20])  # ego faces +y, its right is -x
    np.testing.assert_allclose(ego_xy, (d[1], -(-d[0])), atol=1e-5)
    np.testing.assert_allclose(ego_xy, (27.75, -5.25), atol=1e-5)
    # the in-memory reader gives the same frames
    ep = AC.open_episode("train", recordings / "Train" / "3")
    mem = AC.read_episode(ep, cfg_for(recordings, out))
    assert ep.frame_ids == [11129, 11130, 11131] and sorted(ep.sensors) == sorted([EGO, NEAR, MID, FAR, 999])
    mem[C.INDEX] = tr[C.INDEX][:3]
    assert (mem == tr[:3]).all()
    # diagnostics are all False for real data
    for m in C.MODALITIES:
        assert not tr[C.hazard_visible_key(m)].any()
    # meta.json: counts, label balance, skip summary
    on_disk = json.loads((out / "meta.json").read_text())
    assert on_disk["source"] == "autocast" and on_disk["skipped_total"] == 0 and meta["skipped"] == {}
    assert on_disk["splits"]["train"]["brake_frames"] == 2 and on_disk["splits"]["test"]["episodes"] == 1
    assert on_disk["splits"]["train"]["stats"]["slot2_lidar"] == 5
    assert not (tmp_path / "converted.converting").exists()


def test_options_nearest_first_rgb_sensor_threshold(recordings, tmp_path):
    AC.convert(cfg_for(recordings, tmp_path / "o", "max_collaborators=1", "rgb_sensor=Left",
                       "brake_threshold=0.5", "scenario_name=left_turn", "hazard_present=none", "splits.train=Val", "splits.test=null"))
    td = open_dataset(tmp_path / "o")["train"]
    assert list(open_dataset(tmp_path / "o")) == ["train"]
    assert td[C.VALID].shape == (3, 2) and td[C.VALID].all()
    torch.testing.assert_close(td[C.POSE][:, 1], torch.tensor([EXPECTED_POSE[NEAR]] * 3, dtype=torch.float32))
    assert td[C.RGB_PIXELS][:, 0].reshape(3, 3, -1).float().mean(-1).round().tolist() == [[0, 255, 0]] * 3
    assert td[C.LABEL].tolist() == [1.0, 0.0, 0.0] and not td[C.HAZARD_PRESENT].any()
    assert (td[C.SCENARIO_ID] == 1).all()
    AC.convert(cfg_for(recordings, tmp_path / "w", "max_collaborators=1", "vehicles_only=false"))
    td = open_dataset(tmp_path / "w")["test"]
    torch.testing.assert_close(td[C.POSE][:, 1], torch.tensor([[2.0, 0.0, math.pi / 2]] * 3))  # the walker


def test_converted_data_runs_a2maml_forward_and_the_trainer(recordings, tmp_path):
    from omegaconf import OmegaConf

    from tests.conftest import build, compose_config
    from trainers.train import run

    out = tmp_path / "converted"
    AC.convert(cfg_for(recordings, out))
    data = open_dataset(out)
    model = build("a2maml", num_agents=data["train"][C.AGENTS].batch_size[1])
    model.eval()
    with torch.no_grad():
        res = model(data["train"][:4].clone())
    assert res["logit"].shape == (4,) and torch.isfinite(res["logit"]).all()
    cfg = compose_config(["data=autocast", f"data.path={out}", "trainer.epochs=1", "trainer.batch_size=4",
                          "trainer.progress=false", "data.progress=false", "trainer.dagger_rounds=3",
                          f"run_dir={tmp_path / 'run'}"])
    with pytest.raises(ValueError, match="hazard_map_weight=.* pass method.hazard_map_weight=0"):  # no hazard truth
        run(cfg)
    cfg = compose_config(["data=autocast", f"data.path={out}", "trainer.epochs=1", "trainer.batch_size=4",
                          "trainer.progress=false", "data.progress=false", "trainer.dagger_rounds=3",
                          "method.hazard_map_weight=0", f"run_dir={tmp_path / 'run2'}"])
    assert OmegaConf.to_object(cfg.data).source == "autocast"
    result = run(cfg)
    assert math.isfinite(result["adr"]) and result["dataset"] == str(out)
    # loop=dagger's rounds cannot drive recorded data: not applied, and recorded as such
    assert cfg.trainer.dagger_rounds > 0 and result["dagger_rounds_run"] == 0 and result["dagger_frames"] == 0


# ------------------------------------------------------------------------------- bad input
EP3 = ("Train", "3", "episode_00003")
EP7 = ("Train", "7", "episode_00007")


def _missing_file(root):  # a sensor file missing (its folder exists)
    (root.joinpath(*EP3) / f"{MID}_LIDAR" / "11130.npy").unlink()


def _truncated(root):  # truncated .npy
    f = root.joinpath(*EP3) / f"{NEAR}_LIDAR" / "11131.npy"
    raw = f.read_bytes()
    f.write_bytes(raw[: len(raw) // 2])


def _orphan(root):  # sensor files of a frame without its measurement
    np.save(root.joinpath(*EP3) / f"{EGO}_LIDAR" / "11140.npy", cloud(EGO, 11140))


def _png(root):  # unreadable PNG
    (root.joinpath(*EP7) / f"{EGO}_RGB" / "20500.png").write_bytes(b"\x89PNG not really")


def _nan(root):  # NaN in LiDAR
    nan = cloud(EGO, 20501)
    nan[3, 0] = np.nan
    np.save(root.joinpath(*EP7) / f"{EGO}_LIDAR" / "20501.npy", nan)


def _json(root):  # corrupt measurement JSON (in a third train episode)
    write_episode(root, "Train", 9, [40000, 40001], [0.0, 1.0])
    (root / "Train" / "9" / "episode_00009" / "measurements" / "40000.json").write_text('{"ego_vehicle_id": 1')


def _no_episode(root):  # a trace folder without its episode folder
    (root / "Train" / "11").mkdir()


PROBLEMS = {
    "missing": (_missing_file, r"202_LIDAR: no file for frame 11130"),
    "truncated": (_truncated, r"11131\.npy: unreadable LiDAR file"),
    "orphan": (_orphan, r"frame 11140 has sensor files but no measurements"),
    "png": (_png, r"20500\.png: unreadable image"),
    "nan": (_nan, r"20501\.npy: 1 of 24 points are NaN"),
    "json": (_json, r"40000\.json: unreadable measurement JSON"),
    "no_episode": (_no_episode, r"Train/11: no episode folder episode_00011/"),
}


def _break(root: Path):
    """Every problem at once: one per frame of Train/3 and Train/7 (Val/12 stays clean)."""
    for fn, _ in PROBLEMS.values():
        fn(root)


def test_bad_frames_are_counted_skips_with_a_summary(recordings, tmp_path, capsys):
    _break(recordings)
    out = tmp_path / "o"
    meta = AC.convert(cfg_for(recordings, out))
    assert meta["splits"]["train"]["skipped"] == {"missing_sensor_file": 1, "bad_lidar": 1, "missing_measurement": 1,
                                                  "bad_rgb": 1, "nonfinite_lidar": 1, "bad_measurement": 1,
                                                  "bad_episode": 1}
    assert meta["skipped_total"] == 7 and meta["splits"]["test"]["skipped"] == {}
    tr = open_dataset(out)["train"]
    assert tr[C.FRAME_ID].tolist() == [11129, 40001] and tr[C.INDEX].tolist() == [0, 1]
    assert json.loads((out / "meta.json").read_text())["skipped"]["bad_lidar"] == 1
    text = capsys.readouterr().out
    assert "skipped" in text and "bad_lidar" in text and "11131.npy" in text


def test_missing_file_unavailable_and_nan_drop_keep_frames(recordings, tmp_path):
    _break(recordings)
    meta = AC.convert(cfg_for(recordings, tmp_path / "o", "missing_file=unavailable", "lidar.nonfinite=drop"))
    tr = open_dataset(tmp_path / "o")["train"]
    assert 11130 in tr[C.FRAME_ID].tolist() and 20501 in tr[C.FRAME_ID].tolist()
    row = tr[C.FRAME_ID].tolist().index(11130)
    assert tr[C.LIDAR_AVAILABLE][row].tolist() == [True, True, False, False]  # MID's file missing -> masked
    assert meta["splits"]["train"]["stats"]["nonfinite_points_dropped"] == 1
    assert "missing_sensor_file" not in meta["skipped"] and "nonfinite_lidar" not in meta["skipped"]


@pytest.mark.parametrize("problem", sorted(PROBLEMS))
def test_on_error_raise_names_the_file(recordings, tmp_path, problem):
    fn, match = PROBLEMS[problem]
    fn(recordings)
    with pytest.raises(AC.AutocastError, match=match):
        AC.convert(cfg_for(recordings, tmp_path / "o", "on_error=raise"))
    assert not (tmp_path / "o").exists()


def test_wrong_root_is_a_clear_error(tmp_path):
    with pytest.raises(AC.AutocastError, match=rf"{tmp_path / 'nope'} does not exist.*episode_"):
        AC.convert(cfg_for(tmp_path / "nope", tmp_path / "o"))
    (tmp_path / "flat" / "measurements").mkdir(parents=True)
    with pytest.raises(AC.AutocastError, match=r"flat/Train does not exist \(root .* holds \['measurements'\]\)"):
        AC.convert(cfg_for(tmp_path / "flat", tmp_path / "o"))
    with pytest.raises(ValueError, match="on_error"):
        AC.convert(cfg_for(tmp_path / "flat", tmp_path / "o", "on_error=ignore"))


def test_cli_converts_and_reports_errors(recordings, tmp_path):
    env = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}
    cmd = [sys.executable, "-m", "trainers.convert_autocast", f"out={tmp_path / 'o'}", "image_size=[8,8]",
           "lidar.npoints=16", "progress=false"]
    bad = subprocess.run(cmd + [f"root={tmp_path / 'missing'}"], capture_output=True, text=True, cwd=tmp_path,
                         env=env, timeout=120)
    assert bad.returncode == 2 and "does not exist" in bad.stderr and "Traceback" not in bad.stderr
    ok = subprocess.run(cmd + [f"root={recordings}"], capture_output=True, text=True, cwd=tmp_path, env=env,
                        timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert "train: 5 frames" in ok.stdout and open_dataset(tmp_path / "o")["train"].batch_size[0] == 5
    assert not (tmp_path / "outputs").exists()


# ------------------------------------------------------------------------------- resumption
def _assert_same(a_dir: Path, b_dir: Path):
    a, b = open_dataset(a_dir), open_dataset(b_dir)
    assert sorted(a) == sorted(b)
    for split in a:
        assert (a[split] == b[split]).all(), split
    ma, mb = (json.loads((d / "meta.json").read_text()) for d in (a_dir, b_dir))
    for k in ("config_hash", "skipped", "skipped_total"):
        assert ma[k] == mb[k]
    for split in ma["splits"]:
        ma["splits"][split].pop("files"), mb["splits"][split].pop("files")
        assert ma["splits"][split] == mb["splits"][split]


def test_interrupted_conversion_resumes_to_the_same_result(recordings, tmp_path):
    full = tmp_path / "full"
    AC.convert(cfg_for(recordings, full))
    out = tmp_path / "resumed"
    seen = []

    def stop_after_first(split, trace, report):
        seen.append((split, trace))
        raise KeyboardInterrupt("simulated interruption")

    with pytest.raises(KeyboardInterrupt):
        AC.convert(cfg_for(recordings, out), on_episode_done=stop_after_first)
    work = tmp_path / "resumed.converting"
    assert seen == [("train", 3)] and (work / "train" / "3.json").is_file() and not out.exists()
    (work / "train" / "7").mkdir()  # debris of an episode interrupted half-way: redone
    (work / "train" / "7" / "junk").write_text("x")
    redone = []
    AC.convert(cfg_for(recordings, out), on_episode_done=lambda s, t, r: redone.append((s, t)))
    assert redone == [("train", 7), ("test", 12)]  # train/3 was not converted again
    _assert_same(full, out)
    assert not work.exists()
    # a finished directory with the same config: nothing to do; another config: refused
    AC.convert(cfg_for(recordings, out))
    with pytest.raises(AC.AutocastError, match="another config"):
        AC.convert(cfg_for(recordings, out, "comm_range=20"))


@pytest.mark.parametrize("report", ['{"frames": 3', "[1]", '{"frames": 300, "skipped": {}, "stats": {}, "examples": []}',
                                    '{"frames": "3", "skipped": {}, "stats": {}, "examples": []}', "NaN"])
def test_a_damaged_episode_report_in_the_work_folder_is_named_and_redone(recordings, tmp_path, report):
    """A torn or edited ``<out>.converting/<split>/<trace>.json`` is named in a warning and that
    episode is converted again: the rerun ends in the uninterrupted result, not a bare JSON error,
    a TypeError, or frames assembled that were never written."""
    full = tmp_path / "full"
    AC.convert(cfg_for(recordings, full))
    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        AC.convert(cfg_for(recordings, out), on_episode_done=lambda *a: (_ for _ in ()).throw(KeyboardInterrupt()))
    bad = tmp_path / "resumed.converting" / "train" / "3.json"
    bad.write_text(report)
    redone = []
    with pytest.warns(UserWarning, match=r"3\.json.*converting episode train/3 again"):
        AC.convert(cfg_for(recordings, out), on_episode_done=lambda s, t, r: redone.append((s, t)))
    assert redone[0] == ("train", 3)
    _assert_same(full, out)


def test_an_out_that_is_a_file_is_named_as_a_file(recordings, tmp_path):
    (tmp_path / "f").write_text("")
    with pytest.raises(AC.AutocastError, match=r"out=.*f is a file, not a dataset directory"):
        AC.convert(cfg_for(recordings, tmp_path / "f"))


def test_resume_with_another_config_is_refused(recordings, tmp_path):
    out = tmp_path / "o"
    with pytest.raises(KeyboardInterrupt):
        AC.convert(cfg_for(recordings, out), on_episode_done=lambda *a: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(AC.AutocastError, match="another config.*resume=false"):
        AC.convert(cfg_for(recordings, out, "lidar.voxel_size=0.25"))
    AC.convert(cfg_for(recordings, out, "lidar.voxel_size=0.25", "resume=false"))
    assert open_dataset(out)["train"].batch_size[0] == 5


@pytest.mark.parametrize("field", ["brake", "collaborator_velocity", "ego_velocity", "transform"])
def test_non_finite_measurements_are_skipped_never_stored(recordings, tmp_path, field):
    """JSON's NaN / Infinity in a brake, a speed or a pose skips that frame with its reason
   : `brake: NaN` used to become label 0 and `Infinity` a stored speed."""
    path = recordings / "Val" / "12" / "episode_00012" / "measurements" / "31001.json"
    meas = json.loads(path.read_text())
    if field == "brake":
        meas["brake"] = float("nan")
    elif field == "collaborator_velocity":
        meas["other_actors"][str(MID)]["velocity"] = float("inf")
    elif field == "ego_velocity":
        meas["other_actors"][str(EGO)]["velocity"] = float("inf")
    else:
        meas["other_actors"][str(NEAR)]["transform"]["x"] = float("nan")
    path.write_text(json.dumps(meas))  # json writes NaN / Infinity literals, as a careless logger would
    meta = AC.convert(cfg_for(recordings, tmp_path / "o"))
    assert meta["splits"]["test"]["skipped"] == {"nonfinite_measurement": 1}
    te = open_dataset(tmp_path / "o")["test"]
    assert 31001 not in te[C.FRAME_ID].tolist()
    assert torch.isfinite(te[C.SPEED]).all() and torch.isfinite(te[C.POSE]).all()


def test_the_converter_requires_out_and_root(recordings, tmp_path, monkeypatch):
    """Without out= the dataset used to be written into a folder named '???'."""
    monkeypatch.chdir(tmp_path)
    cfg = AC.as_config(compose([f"root={recordings}", "image_size=[16,16]", "lidar.npoints=32", "progress=false"]))
    with pytest.raises(ValueError, match="out: is required"):
        AC.convert(cfg)
    assert not (tmp_path / "???").exists()


def test_skip_reasons_are_the_documented_list():
    """Every reason the converter counts is in SKIP_REASONS (the skip report's keys); another is refused."""
    assert AC.AutocastError("x", "bad_rgb").reason == "bad_rgb"
    with pytest.raises(ValueError, match="not one of"):
        AC.AutocastError("x", "bad_weather")
