"""World-model training under DistributedDataParallel: 2 gloo ranks on the CPU compute what one process computes.

Two processes (torch.multiprocessing, one thread each) join a gloo group as torchrun would set them up; at equal
global batch and seed their parameters after a few updates equal one process's within float tolerance — with padded
windows of different lengths (the masked-mean weighting), a resume half-way under DDP, and rank 0 alone writing.
"""

from __future__ import annotations

import json
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from crispdrive.world_model.checkpoint import load_world_model, make_world_model
from crispdrive.world_model.train import train_dynamics

from .test_train import cfg, make_cache


# Parameters whose gradient is zero in exact arithmetic, so Adam's step on them is the sign of rounding noise (a key
# bias shifts every attention logit of a query equally, and softmax ignores that): no two summation orders agree.
ZERO_GRADIENT = {"temporal.k_proj.bias"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank: int, world: int, port: int, cache: str, out: str, config: dict) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    from crispdrive.utils.distributed import setup, shutdown
    from crispdrive.world_model.config import WorldModelConfig

    d, device = setup("cpu")
    assert (d.rank, d.world_size) == (rank, world)
    c = WorldModelConfig(**config)
    try:
        # half the run, then a resume from rank 0's checkpoint on every rank
        part = train_dynamics(cache, out, c, device, progress=False, checkpoint_every=2, stop_after=2)
        done = train_dynamics(cache, out, c, device, progress=False, checkpoint_every=2)
        model_sum = sum(float(p.detach().double().sum()) for p in load_world_model(out).parameters())
        with open(os.path.join(out, f"rank{rank}.json"), "w") as f:
            json.dump({"part": part["steps"], "done": done["steps"], "new": done["new_steps"],
                       "last": done["last"], "world_size": done["world_size"], "sum": model_sum}, f)
    finally:
        shutdown()


def test_two_ranks_train_as_one_process(tmp_path):
    cache = make_cache(tmp_path / "lat", episodes=3, T=20)
    make_cache(tmp_path / "lat", episodes=2, T=32, seed=1, first=3)  # 4- and 7-step windows: padded by different amounts
    c = cfg(steps=4, batch_size=4)
    ranks = mp.spawn(_rank, args=(2, _free_port(), str(cache), str(tmp_path / "two"), c.to_dict()), nprocs=2,
                     join=False)
    try:  # the one-process reference while the ranks start
        one = train_dynamics(cache, tmp_path / "one", c, torch.device("cpu"), progress=False, checkpoint_every=2)
    finally:
        while not ranks.join():
            pass

    reports = [json.loads((tmp_path / "two" / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["part"] for r in reports] == [2, 2] and [r["done"] for r in reports] == [4, 4]
    assert all(r["new"] == 2 and r["world_size"] == 2 for r in reports)
    # every rank logs the global batch's terms, equal to one process's
    for k, v in one["last"].items():
        assert reports[0]["last"][k] == pytest.approx(v, rel=1e-4, abs=1e-5), k
    a, b = load_world_model(tmp_path / "one").state_dict(), load_world_model(tmp_path / "two").state_dict()
    torch.manual_seed(c.seed)  # the initial weights, as train_dynamics draws them
    init = make_world_model(c, latent_hw=4).state_dict()
    assert max(float((a[k] - v).abs().max()) for k, v in init.items()) > 1e-3  # moved far beyond the tolerance
    for k, v in a.items():
        if k in ZERO_GRADIENT:
            continue
        assert torch.allclose(v, b[k], atol=2e-5, rtol=1e-4), (k, float((v - b[k]).abs().max()))
    # rank 0 alone wrote: one TensorBoard file, the checkpoints and metrics of the 4 steps
    assert len(list((tmp_path / "two" / "tb").iterdir())) == 2  # one per call, not per rank
    assert json.loads((tmp_path / "two" / "ckpt" / "latest.json").read_text())["step"] == 4
    assert json.loads((tmp_path / "two" / "metrics.json").read_text())["world_size"] == 2
