"""The job backends (crispdrive.utils.backends): the local pool and Ray actors give the same results, a worker that
dies mid-job is replaced and its job run again, and `--backend ray` without Ray names the extra."""

from __future__ import annotations

import math
import sys

import pytest

from crispdrive.cli.main import main
from crispdrive.data.collect import CollectConfig, collect
from crispdrive.data.format import episode_identity, read_episode, scan_episodes
from crispdrive.eval.bench import get_bench
from crispdrive.eval.runner import evaluate
from crispdrive.sim.config import SimConfig
from crispdrive.utils.backends import BackendSpec, MissingExtraError, WorkerReplaced, check_backend, make_backend

SMALL = SimConfig(image_width=32, image_height=32)


def test_backend_spec_refuses_unknown_names_and_a_stray_address():
    with pytest.raises(ValueError, match=r"--backend 'dask'; allowed: local, ray"):
        BackendSpec("dask")
    with pytest.raises(ValueError, match=r"--ray-address 'auto' needs --backend ray"):
        BackendSpec("local", address="auto")
    with pytest.raises(ValueError, match=r"--workers 0: must be at least 1"):
        make_backend("local", 0)


def test_ray_backend_without_ray_names_the_extra(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(MissingExtraError, match=r"pip install 'crispdrive\[ray\]'"):
        check_backend("ray")
    assert check_backend("local").name == "local"  # the default needs nothing
    out = tmp_path / "ds"
    assert main(["collect", "--episodes", "1", "--out", str(out), "--backend", "ray", "--quiet"]) == 2
    assert "crispdrive[ray]" in capsys.readouterr().err
    assert not out.exists()  # refused before any work


@pytest.mark.parametrize("name", ["local", "ray"])
def test_a_worker_that_dies_is_replaced_and_its_job_run_again(name, request, tmp_path):
    if name == "ray":
        request.getfixturevalue("ray_local")
    marker = tmp_path / "crashed"
    jobs = list(range(6))
    with make_backend(BackendSpec(name, crash_marker=str(marker)), 2) as backend:
        with pytest.warns(WorkerReplaced, match=rf"one job worker died \({name} backend, crash 1 of this run\); \d+ "
                                                "unfinished jobs? run again"):
            assert backend.map(math.factorial, jobs) == [math.factorial(j) for j in jobs]  # in order, nothing dropped
        assert marker.exists() and backend.restarts == 1
        assert sorted(backend.map_unordered(math.factorial, [4, 5])) == [(0, 24), (1, 120)]  # the workers work on
        with pytest.raises(ValueError, match="factorial"):  # a job's own error reaches the caller, not retried
            backend.map(math.factorial, [3, -1])
        assert backend.restarts == 1
        marker.unlink()
        backend.max_restarts = 0  # more crashes in one batch than allowed: it gives up
        with pytest.raises(RuntimeError, match=rf"job workers \({name} backend\) crashed 1 times"):
            backend.map(math.factorial, jobs)


def _episodes(out):
    """{episode identity: (meta, steps, static)} of a collection (file names end in a random tag)."""
    res = {}
    for rec in scan_episodes(out):
        ep = read_episode(rec.path)
        res[episode_identity(ep.meta)] = (ep.meta, ep.steps, ep.static)
    return res


def test_collect_on_ray_writes_the_same_episodes_as_the_local_pool(ray_local, tmp_path):
    cfg = CollectConfig(episodes=2, scenarios=("HardBrake", "CutIn"), workers=1, sim=SMALL, max_steps=12,
                        expert_styles="uniform")
    collect(tmp_path / "local", cfg, progress=False)  # the local backend in this process
    assert main(["collect", "--scenarios", "HardBrake,CutIn", "--episodes", "2", "--workers", "2", "--backend", "ray",
                 "--out", str(tmp_path / "ray"), "--image-size", "32", "--max-steps", "12", "--expert-styles",
                 "uniform", "--quiet"]) == 0
    local, ray = _episodes(tmp_path / "local"), _episodes(tmp_path / "ray")
    assert sorted(local) == sorted(ray) and len(local) == 2
    for name, (meta, steps, static) in local.items():
        r_meta, r_steps, r_static = ray[name]
        assert meta == r_meta
        assert steps.keys() == r_steps.keys() and static.keys() == r_static.keys()
        for k in steps:
            assert (steps[k] == r_steps[k]).all(), (name, k)
        for k in static:
            assert (static[k] == r_static[k]).all(), (name, k)


def test_evaluate_on_ray_gives_the_same_route_records_as_the_local_pool(ray_local, tmp_path):
    bench = get_bench("crisp-bench").with_seeds([1_000_001])
    bench = type(bench)(bench.name, bench.version, tuple(r for r in bench.routes
                                                         if r.scenario in ("HardBrake", "PedestrianCrossing")))
    kw = dict(styles=["conservative", "aggressive"], sim=SMALL, max_steps=20, progress=False)
    local = evaluate("expert", bench, tmp_path / "local", workers=1, **kw)  # the local backend in this process
    marker = tmp_path / "crashed"
    with pytest.warns(WorkerReplaced, match="one evaluation worker died"):
        ray = evaluate("expert", bench, tmp_path / "ray", workers=2,
                       backend=BackendSpec("ray", crash_marker=str(marker)), **kw)
    assert marker.exists()  # one Ray worker died mid-evaluation; its route was driven again
    assert local["num_routes"] == ray["num_routes"] == 4

    def records(d):
        import json

        recs = json.loads((d / "results.json").read_text())["_checkpoint"]["records"]
        return sorted(({k: v for k, v in r.items() if k != "index"} for r in recs),
                      key=lambda r: (r["route_id"], r["meta"]["style"]))

    assert records(tmp_path / "local") == records(tmp_path / "ray")
    assert local["driving_score"] == ray["driving_score"]


def test_bench_backends_script_smoke(ray_local, tmp_path):
    """benchmarks/bench_backends.py at one cut route: both backends timed, the same records."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_backends.py"
    spec = importlib.util.spec_from_file_location("bench_backends", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.main(["--seeds", "1000000", "--scenarios", "HardBrake", "--workers", "1", "--max-steps", "5",
                    "--image-size", "32", "--json", str(tmp_path / "b.json")])
    assert res["routes"] == 1 and res["identical"] is True
    assert res["local"]["routes_per_minute"] > 0 and res["ray"]["routes_per_minute"] > 0
    assert res["ray_over_local"] == pytest.approx(res["ray"]["routes_per_minute"] / res["local"]["routes_per_minute"])
    with pytest.raises(SystemExit):
        mod.main(["--backends", "dask"])


def test_a_local_ray_that_fails_to_come_up_is_started_again():
    """A loaded machine's raylet can time out waiting for its agents: the start is tried again, up to 3 times."""
    from crispdrive.utils.backends import _start_local_ray

    class FakeRay:
        def __init__(self, failures, message="The current node timed out during startup."):
            self.failures, self.message, self.inits, self.shutdowns = failures, message, 0, 0

        def init(self, **kwargs):
            self.inits += 1
            if self.inits <= self.failures:
                raise Exception(self.message)

        def shutdown(self):
            self.shutdowns += 1

    ok = FakeRay(failures=2)
    with pytest.warns(RuntimeWarning) as caught:
        _start_local_ray(ok)
    assert ok.inits == 3 and ok.shutdowns == 2
    assert ["attempt 1 of 3" in str(w.message) for w in caught] == [True, False]
    with pytest.raises(Exception, match="timed out during startup"), pytest.warns(RuntimeWarning):
        _start_local_ray(FakeRay(failures=3))
    other = FakeRay(failures=1, message="port 6379 in use")
    with pytest.raises(Exception, match="port 6379"):  # any other failure is not retried
        _start_local_ray(other)
    assert other.inits == 1
