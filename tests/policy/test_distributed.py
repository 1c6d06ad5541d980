"""PPO in imagination under DistributedDataParallel: 2 gloo ranks on the CPU compute what one process computes.

Two processes (torch.multiprocessing, one thread each) join a gloo group as torchrun would set them up. Each
imagines half of the global batch (the start steps, styles, Beta actions and prior noise drawn for the whole batch,
its rows kept), the rollouts are joined, and each computes half of every minibatch under DDP. At equal global batch
and seed their policy after a few updates — with the expert-action term on, and a resume half-way — equals one
process's within float tolerance, and rank 0 alone writes.
"""

from __future__ import annotations

import json
import os
import shutil

import pytest
import torch
import torch.multiprocessing as mp

from crispdrive.policy.config import PolicyConfig, get_preset
from crispdrive.policy.ppo import load_policy, train_policy
from crispdrive.utils.distributed import Dist, batch_sample, batch_shard

from ..world_model.test_distributed import _free_port


def _config() -> PolicyConfig:
    # batch 32 over 2 ranks; a minibatch of horizon 6 x 32 / 2 = 96 imagined steps, 48 a rank
    return get_preset("debug").override(updates=4, checkpoint_every=2, bc_coef=1.0, bc_final=0.5,
                                        obs_measurements=True)


def _rank(rank: int, world: int, port: int, run: str, config: dict) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    from crispdrive.utils.distributed import setup, shutdown

    d, device = setup("cpu")
    assert (d.rank, d.world_size) == (rank, world)
    cfg = PolicyConfig.from_dict(config, "the test's config")
    try:
        part = train_policy(run, cfg, device, progress=False, stop_after=2)
        done = train_policy(run, cfg, device, progress=False)  # resumed from rank 0's checkpoint on every rank
        with open(os.path.join(run, f"rank{rank}.json"), "w") as f:
            json.dump({"part": part["updates"], "done": done["updates"], "new": done["new_updates"],
                       "last": done["last"], "world_size": done["world_size"]}, f)
    finally:
        shutdown()


def test_two_ranks_train_the_policy_as_one_process(wm_run, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    for d in (one, two):
        shutil.copytree(wm_run / "world_model", d / "world_model")
    cfg = _config()
    ranks = mp.spawn(_rank, args=(2, _free_port(), str(two), cfg.to_dict()), nprocs=2, join=False)
    try:  # the one-process reference while the ranks start
        ref = train_policy(one, cfg, torch.device("cpu"), progress=False)
    finally:
        while not ranks.join():
            pass

    reports = [json.loads((two / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["part"] for r in reports] == [2, 2] and [r["done"] for r in reports] == [4, 4]
    assert all(r["new"] == 2 and r["world_size"] == 2 for r in reports)
    assert reports[0]["last"] == reports[1]["last"]  # the statistics are the global batch's on every rank
    for k, v in ref["last"].items():
        assert reports[0]["last"][k] == pytest.approx(v, rel=1e-3, abs=1e-5), k
    assert "bc_nll" in ref["last"]
    a, b = load_policy(one)[0].state_dict(), load_policy(two)[0].state_dict()
    for k, v in a.items():
        torch.testing.assert_close(b[k], v, rtol=1e-4, atol=1e-5, msg=k)
    assert json.loads((two / "policy" / "metrics.json").read_text())["world_size"] == 2
    # rank 0 alone wrote: one TensorBoard event file per run of train_policy, checkpoints at 2 and 4
    assert len(list((two / "policy" / "tb").iterdir())) == 2
    assert json.loads((two / "policy" / "ckpt" / "latest.json").read_text())["step"] == 4


def test_batch_sample_outside_a_group_is_the_plain_draw():
    alpha, beta = torch.full((6, 2), 2.0), torch.full((6, 2), 3.0)
    sampler = lambda a, b: torch.distributions.Beta(a, b).sample()  # noqa: E731
    torch.manual_seed(0)
    plain = sampler(alpha, beta)
    torch.manual_seed(0)
    with batch_shard(6, slice(0, 6)):  # one process: its rows are the whole batch
        assert torch.equal(batch_sample(sampler, alpha, beta), plain)


def test_a_batch_that_does_not_split_over_the_ranks_is_refused_by_name():
    with pytest.raises(ValueError, match=r"batch=33 is the global batch .* 2 torchrun processes"):
        Dist(0, 2).shard(33, "batch")
