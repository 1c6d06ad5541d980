"""A full disk (ENOSPC) while a checkpoint is written, at each of its writes in turn: the previous checkpoint stays
the newest intact one (latest.json still names it, every file of it verifies), no temporary file is left behind, and
once there is room again the checkpoint is written whole."""

from __future__ import annotations

import errno

import pytest
import torch
from torch import nn

import crispdrive.utils.atomic as atomic
import crispdrive.utils.checkpoint as ck


def _module(seed: int) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Linear(4, 3)


def _save(d, step, module):
    opt = torch.optim.Adam(module.parameters())
    return ck.save_checkpoint(d, module, {"opt": opt}, step, {"stage": "test"}, "v1")


# save_checkpoint's writes, in order: weights, optimiser state, step JSON, latest.json
WRITES = 4


@pytest.mark.parametrize("fail_at", range(WRITES))
def test_a_full_disk_during_a_checkpoint_keeps_the_previous_one(tmp_path, monkeypatch, fail_at):
    d = tmp_path / "ckpt"
    first = _module(0)
    _save(d, 1, first)
    real = atomic.atomic_write
    calls = {"n": 0}

    def full_disk(final, write, tmp_prefix=".tmp-"):
        k = calls["n"]
        calls["n"] += 1
        if k == fail_at:  # the temporary file gets part of its bytes, then the disk is full
            def torn(f):
                f.write(b"x" * 10)
                raise OSError(errno.ENOSPC, "No space left on device", str(final))
            return real(final, torn, tmp_prefix)
        return real(final, write, tmp_prefix)

    monkeypatch.setattr(atomic, "atomic_write", full_disk)
    with pytest.raises(OSError) as err:
        _save(d, 2, _module(1))
    assert err.value.errno == errno.ENOSPC
    monkeypatch.setattr(atomic, "atomic_write", real)
    assert not list(d.glob(".tmp-*"))
    found = ck.find_checkpoint(d, "v1", resume=True)
    if fail_at < WRITES - 1:  # latest.json not rewritten: checkpoint 1 is the newest
        assert found.stem.name == "step-0000001"
        restored = _module(5)
        ck.restore(found, restored)
        assert all(torch.equal(a, b) for a, b in zip(restored.state_dict().values(), first.state_dict().values()))
    else:  # only latest.json failed: it still names checkpoint 1, whose files are whole
        assert ck.read_latest(d)["step"] == 1 and found.stem.name == "step-0000001"
    _save(d, 2, _module(1))  # room again: written whole, and the newest
    assert ck.find_checkpoint(d, "v1", resume=False).stem.name == "step-0000002"
