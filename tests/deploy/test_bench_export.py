"""benchmarks/bench_export.py at a tiny size: both agents are timed and agree."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

pytest.importorskip("onnxruntime", reason="the onnx extra is not installed (pip install -e '.[onnx]')")


def test_export_benchmark_runs(tmp_path):
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_export.py"
    spec = importlib.util.spec_from_file_location("bench_export", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(["--preset", "debug", "--reps", "3", "--rounds", "2", "--warmup", "1",
                    "--json", str(tmp_path / "b.json")])
    for k in ("pytorch", "onnxruntime"):
        assert out[k]["steps"] == 6 and 0 < out[k]["median_ms"] <= out[k]["p90_ms"]
    assert out["max_abs_action_diff"] <= 1e-4 and out["camera_size"] == 32
    assert (tmp_path / "b.json").is_file()
