"""Smoke test of benchmarks/bench_gpu.py on the CPU: the paper preset's GPU benchmark code at a tiny size."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_gpu.py"


def test_bench_gpu_runs_on_the_cpu(tmp_path):
    spec = importlib.util.spec_from_file_location("bench_gpu", BENCH)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = tmp_path / "gpu.json"
    bench.main(["--device", "cpu", "--steps", "1", "--warmup", "0", "--imagine-batch", "4", "--imagine-reps", "1",
                "--set", "seq_len=3", "--set", "batch_size=2", "--amp", "bf16", "--json", str(out)])
    r = json.loads(out.read_text())
    assert r["recon_target"] == "pixels" and r["amp"] == "bf16" and r["preset"] == "debug"
    assert r["world_model"]["updates_per_s"] > 0 and r["world_model"]["peak_gib"] is None
    assert r["imagination"]["imagined_steps_per_s"] > 0 and r["imagination"]["horizon"] >= 1
