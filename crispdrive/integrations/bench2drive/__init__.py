"""Bench2Drive (CARLA leaderboard 2.0, CARLA 0.9.15): the leaderboard agent (`agent.py`, the file the evaluator
loads; its logic in `driver.py`), the sensor suite and rig check (`rig.py`), GNSS and route (`geo.py`).
docs/bench2drive.md says how to run it. The dataset importer is crispdrive.data.bench2drive (the data layer)."""
