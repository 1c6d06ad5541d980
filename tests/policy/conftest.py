"""A tiny trained world model (debug preset) shared by the policy tests of one test process."""

from __future__ import annotations

import pytest

from crispdrive.cli.main import main


@pytest.fixture(scope="session")
def wm_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("policy_run")
    data, run = root / "ds", root / "run"
    assert main(["collect", "--scenarios", "HardBrake,CutIn", "--episodes", "2", "--out", str(data),
                 "--image-size", "32", "--max-steps", "40", "--expert-styles", "uniform", "--quiet"]) == 0
    assert main(["train-world-model", "--data", str(data), "--preset", "debug", "--run", str(run), "--device", "cpu",
                 "--quiet", "--set", "steps=4"]) == 0
    return run


def sequence_lengths(model, latent_dir, context):
    """Model steps of every (episode, phase) sequence of a latent cache, in StartStates.build's order."""
    from crispdrive.policy.imagination import model_rate_sequences
    from crispdrive.world_model.checkpoint import frame_stride

    return [len(w["is_first"]) for _, _, w in model_rate_sequences(latent_dir, frame_stride(model), context,
                                                                     ["is_first"])]


def expected_starts(lengths, context):
    """The valid start indices of sequences of these lengths: each from its context-th step on."""
    out, off = set(), 0
    for n in lengths:
        out |= set(range(off + context - 1, off + n))
        off += n
    return out
