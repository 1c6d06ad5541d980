"""Bench2Drive leaderboard agent file: pass this file to `leaderboard_evaluator.py --agent` (docs/bench2drive.md).

The evaluator imports this file as a top-level module (so every import here is absolute: crispdrive must be installed
in the evaluator's Python), calls `get_entry_point()` for the class name and looks the class up on the module. The
class, `CrispDriveAgent`, subclasses the leaderboard's `AutonomousAgent`; it is created on that first look-up
(a module `__getattr__`), so this file imports without the leaderboard. It is thin: each leaderboard call goes to a
`Bench2DriveDriver` (crispdrive.integrations.bench2drive.driver), which holds all the logic and is tested without
the leaderboard.

The leaderboard is not on PyPI and crispdrive does not ship it: it is imported from the Python path, or from
$BENCH2DRIVE_ROOT (a Bench2Drive checkout: its `leaderboard/` and `scenario_runner/` are added to sys.path, and
CARLA's `agents` package from $CARLA_ROOT/PythonAPI/carla — or, without a CARLA install, scenario_runner's copy in
srunner/tests/carla_mocks).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from crispdrive.integrations.bench2drive.driver import AgentConfig, Bench2DriveDriver, split_conf_path

ENTRY_POINT = "CrispDriveAgent"
_CLASS = None


def get_entry_point() -> str:
    return ENTRY_POINT


def add_bench2drive_to_path(root: str | Path | None = None) -> list[str]:
    """Put $BENCH2DRIVE_ROOT's (or `root`'s) leaderboard/ and scenario_runner/ on sys.path; returns what was added."""
    root = root if root is not None else os.environ.get("BENCH2DRIVE_ROOT")
    added: list[str] = []
    if not root:
        return added
    root = Path(root)
    if not (root / "leaderboard" / "leaderboard").is_dir():
        raise FileNotFoundError(f"BENCH2DRIVE_ROOT={root}: no leaderboard/leaderboard/ there (expected a Bench2Drive "
                                "checkout holding leaderboard/ and scenario_runner/)")
    paths = [root / "leaderboard", root / "scenario_runner"]
    try:  # srunner needs CARLA's `agents` package: from $CARLA_ROOT, else scenario_runner's own copy of it
        import agents.navigation  # noqa: F401
    except ImportError:
        carla_root = os.environ.get("CARLA_ROOT")
        api = Path(carla_root) / "PythonAPI" / "carla" if carla_root else None
        paths.append(api if api is not None and (api / "agents").is_dir()
                     else root / "scenario_runner" / "srunner" / "tests" / "carla_mocks")
    for p in paths:
        if p.is_dir() and str(p) not in sys.path:
            sys.path.insert(0, str(p))
            added.append(str(p))
    return added


def import_autonomous_agent():
    """(AutonomousAgent, Track) from the leaderboard; ImportError saying how to provide it otherwise."""
    try:
        from leaderboard.autoagents.autonomous_agent import AutonomousAgent, Track
    except ImportError:
        add_bench2drive_to_path()
        try:
            from leaderboard.autoagents.autonomous_agent import AutonomousAgent, Track
        except ImportError as e:
            raise ImportError(f"the CARLA leaderboard is not importable ({e}); run this agent from Bench2Drive's "
                              "leaderboard_evaluator.py, or set BENCH2DRIVE_ROOT to a Bench2Drive checkout "
                              "(its leaderboard/ and scenario_runner/ go on sys.path; they need the carla "
                              "wheel, py_trees==0.8.3, six, shapely, networkx, dictor and transforms3d)") from e
    return AutonomousAgent, Track


def leaderboard_agent_class():
    """The AutonomousAgent subclass (created once)."""
    global _CLASS
    if _CLASS is not None:
        return _CLASS
    AutonomousAgent, Track = import_autonomous_agent()

    class CrispDriveAgent(AutonomousAgent):
        """crispdrive's camera-only Crisp-Drive policy on the leaderboard's SENSORS track."""

        def setup(self, path_to_conf_file):
            conf, save_name = split_conf_path(path_to_conf_file)
            self.track = Track.SENSORS
            self.driver = Bench2DriveDriver(AgentConfig.from_file(conf), save_name=save_name)
            hero = getattr(self, "hero_actor", None)
            if hero is not None:  # the hero's own wheel limit scales the steering command
                try:
                    self.driver.max_steer_deg = float(hero.get_physics_control().wheels[0].max_steer_angle)
                except (AttributeError, IndexError, RuntimeError):
                    pass
            if getattr(self, "_global_plan", None):
                self.driver.set_global_plan(self._global_plan, getattr(self, "_global_plan_world_coord", None))

        def set_global_plan(self, global_plan_gps, global_plan_world_coord):
            super().set_global_plan(global_plan_gps, global_plan_world_coord)
            driver = getattr(self, "driver", None)
            if driver is not None:
                driver.set_global_plan(self._global_plan, self._global_plan_world_coord)

        def sensors(self):
            return self.driver.sensors()

        def run_step(self, input_data, timestamp):
            # Bench2Drive's AutonomousAgent has get_metric_info (the hero's kinematics); the upstream one does not
            metric = getattr(self, "get_metric_info", None)
            info = metric() if metric is not None and getattr(self, "hero_actor", None) is not None else None
            return self.driver.run_step(input_data, timestamp, metric_info=info)

        def destroy(self):
            driver = getattr(self, "driver", None)
            if driver is not None:
                driver.destroy()

    CrispDriveAgent.__module__ = __name__
    _CLASS = CrispDriveAgent
    return _CLASS


def __getattr__(name: str):
    if name == ENTRY_POINT:
        return leaderboard_agent_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
