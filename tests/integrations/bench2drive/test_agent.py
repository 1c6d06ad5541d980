"""The Bench2Drive agent's logic (Bench2DriveDriver) on input data in the leaderboard's format, with the real carla
client wheel; the leaderboard's own classes when BENCH2DRIVE_ROOT names a Bench2Drive checkout."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

carla = pytest.importorskip("carla", reason="the carla client wheel is not installed (pip install 'crispdrive[carla]'; "
                                            "make test installs it)")

from crispdrive.integrations.bench2drive import agent as agent_file  # noqa: E402
from crispdrive.integrations.bench2drive.driver import AgentConfig, Bench2DriveDriver, split_conf_path  # noqa: E402
from crispdrive.integrations.bench2drive.rig import (check_geometry, check_sensor_configuration,  # noqa: E402
                                                     sensor_suite, trained_geometry)


def make_driver(run, recording, style=0.5, **kw):
    where = {k: kw.pop(k) for k in list(kw) if k in ("save_name", "metric_dir")}
    d = Bench2DriveDriver(AgentConfig(run=str(run), style=style, camera_width=64, **kw), **where)
    d.set_global_plan(recording["gps_plan"], recording["world_plan"])
    return d


def drive(driver, ticks):
    out = []
    for data, t in ticks:
        c = driver.run_step(data, t)
        out.append(c)
    return out


def as_tuple(c):
    return (c.steer, c.throttle, c.brake)


def test_run_step_returns_valid_controls_at_10_hz_on_20_hz_ticks(policy_run, recording):
    d = make_driver(policy_run, recording)
    assert d.sensors()[0]["width"] == 64 and d.sensors()[0]["height"] == 64  # square: the sim rig's aspect
    controls = drive(d, recording["ticks"])
    for c in controls:
        assert isinstance(c, carla.VehicleControl)
        assert all(math.isfinite(v) for v in as_tuple(c))
        assert -1.0 <= c.steer <= 1.0 and 0.0 <= c.throttle <= 1.0 and 0.0 <= c.brake <= 1.0
    n = len(recording["ticks"])
    assert d.steps == n and d.acted == n // 2  # acts on every other tick ...
    for k in range(0, n, 2):  # ... and holds its control on the tick between
        assert as_tuple(controls[k + 1]) == as_tuple(controls[k])
    # the geo-reference was fitted from the two plans; the target point is that of the simulator's own observation
    assert abs(d.geo.lat_ref - 49.0) < 1e-6 and abs(d.geo.lon_ref - 8.0) < 1e-6
    obs = d.observation(*recording["ticks"][0])
    assert obs.images.shape == (6, 32, 32, 3) and obs.images.dtype == np.uint8
    assert obs.target_point[0] > 5.0 and abs(obs.target_point[1]) < 5.0  # ahead along the route


def test_the_style_changes_the_control(policy_run, recording):
    ticks = recording["ticks"][:6]
    cons = [as_tuple(c) for c in drive(make_driver(policy_run, recording, style=0.0), ticks)]
    aggr = [as_tuple(c) for c in drive(make_driver(policy_run, recording, style=1.0), ticks)]
    again = [as_tuple(c) for c in drive(make_driver(policy_run, recording, style=0.0), ticks)]
    assert again == cons  # deterministic: the same style drives the same
    # the barely trained policy of the fixture acts near zero, so the styles differ by little, but on every action
    diff = np.abs(np.array(cons) - np.array(aggr))
    assert np.all(diff[::2, [0, 2]] > 1e-6), diff


def test_a_nan_compass_does_not_crash_and_keeps_the_last_heading(policy_run, recording):
    ticks = recording["ticks"][:6]
    nan_ticks = []
    for k, (data, t) in enumerate(ticks):
        data = dict(data)
        if k % 2 or k == 0:  # NaN at the very first tick (no compass seen yet) and on every other tick after
            imu = data["IMU"][1].copy()
            imu[6] = np.nan
            data["IMU"] = (data["IMU"][0], imu)
        nan_ticks.append((data, t))
    d = make_driver(policy_run, recording)
    for c in drive(d, nan_ticks):
        assert all(math.isfinite(v) for v in as_tuple(c))
    ref = make_driver(policy_run, recording)
    ref.observation(*ticks[2])
    good = ref.observation(*ticks[2])
    held = ref.observation(*nan_ticks[3])  # NaN after a finite compass: the last one
    assert np.allclose(held.target_point, good.target_point, atol=0.5)
    first = make_driver(policy_run, recording).observation(*nan_ticks[0])  # before any: the route's direction
    assert first.target_point[0] > 5.0 and np.all(np.isfinite(first.target_point))


def test_bad_input_data_is_refused_naming_the_sensor(policy_run, recording):
    d = make_driver(policy_run, recording)
    data, t = recording["ticks"][0]
    with pytest.raises(ValueError, match="CAM_BACK"):
        d.run_step({**data, "CAM_BACK": (0, np.zeros((64, 64, 3), np.uint8))}, t)
    with pytest.raises(ValueError, match="'SPEED'"):
        d.run_step({k: v for k, v in data.items() if k != "SPEED"}, t)
    fresh = Bench2DriveDriver(AgentConfig(run=str(policy_run), camera_width=64))
    with pytest.raises(RuntimeError, match="set_global_plan"):
        fresh.run_step(data, t)


def test_metric_info_is_saved_per_tick_where_bench2drive_reads_it(policy_run, recording, tmp_path):
    d = make_driver(policy_run, recording, save_name="route0_rep0", metric_dir=str(tmp_path), flush_every=4)
    info = {"acceleration": [0.0, 0.0, 0.0], "angular_velocity": [0.0, 0.0, 0.0], "forward_vector": [1.0, 0.0, 0.0],
            "right_vector": [0.0, 1.0, 0.0], "location": [0.0, 0.0, 0.0], "rotation": [0.0, 0.0, 0.0]}
    for data, t in recording["ticks"][:5]:
        d.run_step(data, t, metric_info=info)
    path = tmp_path / "route0_rep0" / "metric_info.json"
    assert len(json.loads(path.read_text())) == 4  # flushed every 4 ticks
    d.destroy()
    saved = json.loads(path.read_text())
    assert list(saved) == ["0", "1", "2", "3", "4"] and saved["4"]["forward_vector"] == [1.0, 0.0, 0.0]


def test_the_trained_rig_must_match_the_sensors(policy_run):
    geom = trained_geometry(policy_run)
    assert geom.names[0] == "CAM_FRONT" and geom.image_hw == (32, 32)
    check_geometry(geom, sensor_suite(64, 64))  # square frames of the training fields of view
    with pytest.raises(ValueError, match=r"camera 'CAM_FRONT' normalised intrinsic fy/H"):
        check_geometry(geom, sensor_suite(1600, 900))  # 16:9 frames: another vertical field of view
    moved = sensor_suite(64, 64)
    moved[3] = {**moved[3], "x": -1.5}
    with pytest.raises(ValueError, match=r"camera 'CAM_BACK' extrinsic translation"):
        check_geometry(geom, moved)
    with pytest.raises(ValueError, match="same names in the same order"):
        check_geometry(geom, [moved[1], moved[0]] + moved[2:])


def test_our_sensors_pass_our_check_of_the_leaderboard_rules():
    sensors = sensor_suite()
    check_sensor_configuration(sensors)
    cams = [s for s in sensors if s["type"] == "sensor.camera.rgb"]
    assert [c["id"] for c in cams] == ["CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT",
                                       "CAM_BACK_RIGHT"]
    assert {(c["width"], c["height"]) for c in cams} == {(1600, 900)}
    assert [c["fov"] for c in cams] == [70.0, 70.0, 70.0, 110.0, 70.0, 70.0]
    assert {s["type"] for s in sensors} - {"sensor.camera.rgb"} == {"sensor.other.imu", "sensor.other.gnss",
                                                                     "sensor.speedometer"}
    with pytest.raises(ValueError, match="'GPS' is used twice"):
        check_sensor_configuration(sensors + [dict(sensors[-2])])
    with pytest.raises(ValueError, match=r"'far' is mounted 3.\d+ m"):
        check_sensor_configuration(sensors[:1] + [{**sensors[0], "id": "far", "x": -2.5, "z": 1.8}])
    check_sensor_configuration(sensors[:1] + [{**sensors[0], "id": "far", "x": -2.5, "z": 1.8}], save_path_set=True)
    with pytest.raises(ValueError, match="too many sensor.camera.rgb"):
        check_sensor_configuration([{**cams[0], "id": f"c{i}"} for i in range(9)])
    with pytest.raises(ValueError, match="opendrive_map"):
        check_sensor_configuration(sensors + [{"type": "sensor.opendrive_map", "id": "MAP", "reading_frequency": 1}])
    with pytest.raises(ValueError, match="'LIDAR' has type"):
        check_sensor_configuration(sensors + [{"type": "sensor.lidar.foo", "id": "LIDAR"}])


def test_the_agent_config_and_its_path(tmp_path, policy_run):
    conf = tmp_path / "agent.json"
    conf.write_text(json.dumps({"run": os.path.relpath(policy_run, tmp_path), "style": 0.2}))
    assert split_conf_path(f"{conf}+RouteScenario_1711_rep0") == (str(conf), "RouteScenario_1711_rep0")
    assert split_conf_path(str(conf)) == (str(conf), None)
    assert split_conf_path(f"{conf}+route_a+route_b") == (str(conf), "route_b")  # the evaluator's second route
    cfg = AgentConfig.from_file(conf)
    assert cfg.style == 0.2 and os.path.samefile(cfg.run, policy_run)
    for bad, match in (({"run": "r", "style": 1.5}, "style"), ({"run": "r", "device": "cuda"}, "device"),
                       ({"run": "r", "speed": 3}, "unknown keys"), ({"run": "r", "jpeg_quality": 0}, "jpeg_quality")):
        conf.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=match):
            AgentConfig.from_file(conf)
    assert agent_file.get_entry_point() == "CrispDriveAgent"


# ------------------------------------------------------------------------------------ the real leaderboard code
def _leaderboard():
    root = os.environ.get("BENCH2DRIVE_ROOT")
    if not root:
        pytest.skip("BENCH2DRIVE_ROOT is not set: point it at a Bench2Drive checkout (its leaderboard/ and "
                    "scenario_runner/, with py_trees==0.8.3, six, shapely, networkx, dictor, transforms3d installed) "
                    "to test against the leaderboard's own code")
    agent_file.add_bench2drive_to_path(root)
    from leaderboard.autoagents import agent_wrapper, autonomous_agent

    return agent_wrapper, autonomous_agent


def test_the_leaderboard_accepts_our_sensors(policy_run, recording):
    agent_wrapper, autonomous_agent = _leaderboard()
    track = autonomous_agent.Track.SENSORS
    agent_wrapper.validate_sensor_configuration(sensor_suite(), track, "SENSORS")
    agent_wrapper.validate_sensor_configuration(make_driver(policy_run, recording).sensors(), track, "SENSORS")
    bad = sensor_suite() + [{**sensor_suite()[0], "id": "far", "x": -2.5, "z": 1.8}]
    if not os.environ.get("SAVE_PATH"):
        with pytest.raises(Exception, match="radius"):
            agent_wrapper.validate_sensor_configuration(bad, track, "SENSORS")
        with pytest.raises(ValueError, match="far"):
            check_sensor_configuration(bad)


def test_the_leaderboard_agent_class_drives(policy_run, recording, tmp_path):
    _, autonomous_agent = _leaderboard()
    cls = getattr(agent_file, agent_file.get_entry_point())
    assert issubclass(cls, autonomous_agent.AutonomousAgent)
    agent = cls.__new__(cls)  # AutonomousAgent.__init__ needs a live CARLA world (get_hero)
    agent.hero_actor = None
    agent._global_plan = agent._global_plan_world_coord = None
    conf = tmp_path / "agent.json"
    conf.write_text(json.dumps({"run": str(policy_run), "camera_width": 64}))
    agent.setup(f"{conf}+route_rep0")
    agent.set_global_plan(recording["gps_plan"], recording["world_plan"])
    assert agent.track == autonomous_agent.Track.SENSORS
    assert [s["id"] for s in agent.sensors()][:1] == ["CAM_FRONT"]
    for data, t in recording["ticks"][:4]:
        c = agent.run_step(data, t)
        assert isinstance(c, carla.VehicleControl) and math.isfinite(c.steer)
    agent.destroy()
