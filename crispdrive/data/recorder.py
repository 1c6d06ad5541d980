"""Turn environment steps into an `Episode` (Dreamer convention, see `crispdrive.data.format`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..sim.env import AGENT_FEATURES, EGO_FEATURES, CrispDriveEnv
from ..core.reward import RAW_NAMES, TERM_NAMES
from .format import Episode

FLAG_NAMES = ("outside_route_lanes", "off_road", "in_junction")


class EpisodeRecorder:
    """Collects (observation, info) after reset and after every step, plus the action taken in between."""

    def __init__(self, env: CrispDriveEnv, record_semantic: bool = False):
        self.env = env
        self.record_semantic = record_semantic
        self.rows: list[dict[str, Any]] = []
        self.events: list[dict] = []

    def start(self, obs: dict, info: dict) -> None:
        self.rows = []
        self.events = []
        self._add(obs, info, prev_action=np.zeros(2, np.float32), reward=0.0)

    def step(self, action: np.ndarray, obs: dict, reward: float, info: dict,
             expert_action: np.ndarray | None = None) -> None:
        """`action` is the executed action a_t; `expert_action` the expert's decision before the collection noise
        (stored as `expert_action`, the imitation label; the executed action when not given)."""
        self.rows[-1]["action"] = np.asarray(action, np.float32)
        self.rows[-1]["expert_action"] = np.asarray(action if expert_action is None else expert_action, np.float32)
        self._add(obs, info, prev_action=np.asarray(action, np.float32), reward=float(reward))

    def _add(self, obs: dict, info: dict, prev_action: np.ndarray, reward: float) -> None:
        agents, mask = info["agents"], info["agents_mask"]
        rel_d, rel_t = info["relevance"]["distance"], info["relevance"]["ttc"]
        row = {
            "images": obs["images"],
            "speed": np.float32(obs["speed"][0]),
            "command": np.int64(obs["command"]),
            "target_point": obs["target_point"].astype(np.float32),
            "action": np.zeros(2, np.float32),
            "expert_action": np.zeros(2, np.float32),
            "prev_action": prev_action,
            "reward": np.float32(reward),
            "ego": self.env.ego_vector(info),
            "agents": agents,
            "agents_mask": mask,
            "rel_dist": rel_d,
            "rel_ttc": rel_t,
            "rel_grid_dist": info["relevance"]["grid_distance"].astype(np.uint8),
            "rel_grid_ttc": info["relevance"]["grid_ttc"].astype(np.uint8),
            "route_completion": np.float32(info["route"]["completion"]),
        }
        for name in TERM_NAMES + RAW_NAMES:
            row[f"rt_{name}"] = np.float32(info["reward_terms"][name])
        for name in FLAG_NAMES:
            row[f"flag_{name}"] = bool(info["flags"][name])
        if self.record_semantic and "semantic" in obs:
            row["semantic"] = obs["semantic"]
        t = len(self.rows)
        for e in info["events"]:
            self.events.append({"step": t, **e})
        self.rows.append(row)

    def finish(self, terminated: bool, meta: dict[str, Any]) -> Episode:
        rows = self.rows
        T = len(rows)
        steps = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
        steps["is_first"] = np.arange(T) == 0
        steps["is_last"] = np.arange(T) == T - 1
        steps["is_terminal"] = steps["is_last"] & bool(terminated)
        env = self.env
        static = {
            "extrinsics": env.rig.extrinsics().astype(np.float32),
            "intrinsics": env.rig.intrinsics().astype(np.float32),
            "route_points": env.world.route.points.astype(np.float32),
        }
        meta = {
            **meta,
            "events": self.events,
            "camera_names": list(env.rig.names),
            "ego_features": list(EGO_FEATURES),
            "agent_features": list(AGENT_FEATURES),
            "reward_terms": list(TERM_NAMES),
            "reward_raw": list(RAW_NAMES),
            "sim_config": env.config.to_dict(),
            "rig": env.rig.to_dict(),
        }
        return Episode(steps=steps, static=static, meta=meta).validate()
