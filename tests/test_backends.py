"""Backends: a process pool and Ray give the same results in item order; every way Ray can be missing,
unreachable or wrong is one line and exit 2, before a campaign writes anything."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import pytest

from sr_mav.backends import Backend, in_order
from sr_mav.backends.ray_tasks import RayRunner, check_reachable
from sr_mav.errors import BackendError, UsageError

SPEC = ('[campaign]\ngovernors = ["baseline", "analytic"]\nattacks = ["none", "hijack"]\nseeds = "0-1"\n'
        "[config.mission]\nstart = [1.0, 1.0, 1.0]\ngoal = [1.3, 1.3, 1.3]\nmax_time_s = 30.0\n")


def square(shared: int, item: int) -> int:
    if item < 0:
        raise UsageError(f"item {item} is negative")
    return shared + item * item


def start(*args: str, block_ray: bool = False) -> subprocess.Popen:
    """The real command line, started; ``block_ray`` runs it as on a machine without Ray."""
    block = "import sys; sys.modules['ray'] = None; " if block_ray else ""
    code = f"{block}from sr_mav.cli import main; raise SystemExit(main({list(args)!r}))"
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def side_by_side(*procs: subprocess.Popen) -> list[subprocess.CompletedProcess]:
    """Commands started together and waited for (independent runs: each its own folder, seeded results):
    most of a Ray run is its start-up, waiting, so the pool's run beside it costs little wall time."""
    done = []
    try:
        for proc in procs:
            out, err = proc.communicate(timeout=300)
            done.append(subprocess.CompletedProcess(proc.args, proc.returncode, out, err))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    return done


def one_line_error(done: subprocess.CompletedProcess, text: str) -> None:
    assert done.returncode == 2, done.stderr
    lines = [line for line in done.stderr.strip().splitlines() if line.startswith("sr-mav: error:")]
    assert len(lines) == 1 and text in lines[0], done.stderr
    assert "Traceback" not in done.stderr


def results(folder) -> dict:
    lines = [json.loads(line) for line in (folder / "results.jsonl").read_text().splitlines()]
    return {r["id"]: {k: v for k, v in r.items() if k != "wall_s"} for r in lines}


@pytest.mark.parametrize("workers", [1, 2])
def test_the_pool_gives_every_result_once(workers):
    items = list(range(7))
    got = in_order(Backend(workers=workers).run(square, 10, items), len(items))
    assert got == [10 + i * i for i in items]


def test_a_consumer_that_stops_early_leaves_no_pool_behind():
    runs = Backend(workers=2).run(square, 0, list(range(50)))
    next(runs)
    runs.close()  # the pool's finally: pending jobs cancelled, workers joined


@pytest.mark.parametrize("kwargs, text", [
    ({"name": "spark"}, "unknown backend"),
    ({"workers": 0}, "at least 1"),
    ({"address": "10.0.0.1:6379"}, "needs --backend ray"),
])
def test_bad_backend_options_are_one_line(kwargs, text):
    with pytest.raises(UsageError, match=text):
        Backend(**kwargs)


def test_an_address_nobody_answers_is_refused_at_once():
    with socket.socket() as s:  # a port that was free a moment ago: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    with pytest.raises(BackendError, match="no Ray cluster answers"):
        check_reachable(f"127.0.0.1:{port}")
    assert time.perf_counter() - t0 < 5.0
    for bad in ("nohost", "host:port", "host:70000", ":6379"):
        with pytest.raises(BackendError, match="HOST:PORT"):
            check_reachable(bad)


def test_ray_runs_jobs_in_any_order_and_returns_a_job_error_as_raised():
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # Ray's workers cannot import tests/
    with RayRunner(workers=2) as runner:
        assert runner.cpus == 2
        got = in_order(runner.run(square, 1, list(range(9))), 9)
        assert got == [1 + i * i for i in range(9)]
        with pytest.raises(UsageError, match="item -3 is negative"):
            list(runner.run(square, 0, [1, 2, -3, 4]))


def test_a_campaign_on_ray_equals_the_pool(tmp_path):
    spec = tmp_path / "c.toml"
    spec.write_text(SPEC)
    pool, ray = side_by_side(
        start("campaign", str(spec), "--out", str(tmp_path / "pool"), "--workers", "2", "--json"),
        start("campaign", str(spec), "--out", str(tmp_path / "ray"), "--backend", "ray", "--json"))
    assert pool.returncode == 0 and ray.returncode == 0, pool.stderr + ray.stderr
    assert len(results(tmp_path / "pool")) == 8
    assert results(tmp_path / "pool") == results(tmp_path / "ray")
    assert json.loads(pool.stdout)["cells"] == json.loads(ray.stdout)["cells"]


def test_eval_on_ray_equals_the_pool():
    args = ("eval", "--governors", "baseline,analytic", "--seeds", "0-2", "--attack", "hijack", "--json")
    pool, ray = side_by_side(start(*args), start(*args, "--backend", "ray"))
    assert pool.returncode == 0 and ray.returncode == 0, pool.stderr + ray.stderr
    a, b = json.loads(pool.stdout), json.loads(ray.stdout)
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in a["runs"]]
    assert strip == [{k: v for k, v in r.items() if k != "wall_s"} for r in b["runs"]]
    assert a["governors"] == b["governors"]


def test_ray_missing_unreachable_or_absent_is_one_line_and_writes_nothing(tmp_path):
    spec = tmp_path / "c.toml"
    spec.write_text(SPEC)
    out = tmp_path / "o"
    cases = [  # five independent refusals, run side by side
        (start("campaign", str(spec), "--out", str(out), "--backend", "ray", block_ray=True),
         "pip install 'sr-mav[ray]'"),
        (start("eval", "--seeds", "0", "--backend", "ray", block_ray=True), "pip install 'sr-mav[ray]'"),
        (start("campaign", str(spec), "--out", str(out), "--backend", "ray", "--address", "127.0.0.1:1"),
         "no Ray cluster answers at 127.0.0.1:1"),
        (start("campaign", str(spec), "--out", str(out), "--address", "127.0.0.1:1"), "needs --backend ray"),
        (start("campaign", str(spec), "--out", str(out), "--workers", "0"), "whole number >= 1"),
    ]
    for done, (_, text) in zip(side_by_side(*(proc for proc, _ in cases)), cases):
        one_line_error(done, text)
    assert not out.exists()


def blas_threads(_, item):
    import os

    return os.environ.get("OPENBLAS_NUM_THREADS")


def test_pool_workers_do_linear_algebra_on_one_thread_and_this_process_is_untouched(monkeypatch):
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    assert in_order(Backend(workers=2).run(blas_threads, None, [0, 1, 2]), 3) == ["1", "1", "1"]
    import os

    assert "OPENBLAS_NUM_THREADS" not in os.environ
