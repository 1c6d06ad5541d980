"""The CUDA code paths of crispdrive.utils.device and .distributed, run as the same code on the CPU."""

from __future__ import annotations

import pytest
import torch

from crispdrive.utils.device import autocast, check_amp, resolve_device, set_determinism, to_device
from crispdrive.utils.distributed import Dist, batch_rand, batch_randn, batch_shard, env_dist


def test_to_device_and_autocast_on_cpu():
    batch = {"x": torch.arange(6.0).reshape(2, 3), "m": torch.ones(2, dtype=torch.bool)}
    out = to_device(batch, torch.device("cpu"))
    assert all(torch.equal(out[k], batch[k]) and out[k].device.type == "cpu" for k in batch)
    lin = torch.nn.Linear(3, 2)
    with autocast(torch.device("cpu"), "bf16"):
        assert lin(out["x"]).dtype == torch.bfloat16
    with autocast(torch.device("cpu"), "off"):
        assert lin(out["x"]).dtype == torch.float32
    with pytest.raises(ValueError, match="amp='fp16'.*off, bf16"):
        check_amp("fp16")
    with pytest.raises(ValueError, match="--device 'tpu'"):
        resolve_device("tpu")
    set_determinism(3)
    a = torch.rand(3)
    set_determinism(3)
    assert torch.equal(a, torch.rand(3))


def test_world_model_trains_under_bf16_autocast(tmp_path):
    from crispdrive.world_model.config import get_preset
    from crispdrive.world_model.train import train_dynamics

    from ..world_model.test_train import cfg, make_cache

    with pytest.raises(ValueError, match="amp"):
        get_preset("debug").override(amp="fp16")
    m = train_dynamics(make_cache(tmp_path / "lat"), tmp_path / "w", cfg(amp="bf16", steps=2), torch.device("cpu"),
                       progress=False)
    assert m["new_steps"] == 2 and m["skipped_steps"] == 0
    assert all(torch.isfinite(torch.tensor(v)) for v in m["last"].values())


def test_shards_and_rank_independent_draws(monkeypatch):
    d = Dist(rank=1, world_size=2)
    assert d.shard(8) == slice(4, 8) and Dist().shard(5) == slice(0, 5)
    with pytest.raises(ValueError, match="batch_size=5 is the global batch.*2 torchrun processes"):
        d.shard(5)
    torch.manual_seed(0)
    full = torch.randn(6, 3)
    full_u = torch.rand(6, generator=torch.Generator().manual_seed(1))
    for rows in (slice(0, 2), slice(2, 4), slice(4, 6)):
        torch.manual_seed(0)
        with batch_shard(6, rows):
            assert torch.equal(batch_randn(torch.zeros(2, 3)), full[rows])
            assert torch.equal(batch_rand((2,), torch.Generator().manual_seed(1)), full_u[rows])
            with pytest.raises(RuntimeError, match="first dimension must be this rank's 2 rows"):
                batch_randn(torch.zeros(3, 2))
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(k, raising=False)
    assert env_dist() == Dist()
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "2")
    with pytest.raises(ValueError, match="RANK=2, WORLD_SIZE=2"):
        env_dist()
