"""Connections to other driving stacks: `bench2drive` (the Bench2Drive / CARLA leaderboard agent).

Layer: above policy (the integrations drive a trained policy), below cli. Nothing here imports CARLA or the
leaderboard at import time; the `carla` client wheel is the optional extra `crispdrive[carla]`.
"""
