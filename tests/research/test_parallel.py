"""The worker-process runner (tasks.runtime.parallel): order, requirements, errors, threads."""
from __future__ import annotations

import functools
import multiprocessing as mp
import multiprocessing.queues
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from tasks.core.engine import Dist
from tasks.core.experiment import Experiment, run


class Toy(Experiment):
    """Three variants; ``c`` reads the file ``a`` writes, ``fail`` raises. Each records the
    process and torch thread count it ran with, and when it started. ``sides``: side jobs
    (``boom`` raises), each recording its process and when it started."""

    name = "toy"
    variant_threads = 1

    def __init__(self, folder: str, names=("a", "b", "c"), sides=()) -> None:
        self.folder, self.names, self.sides, self.dist = Path(folder), list(names), list(sides), Dist("cpu")

    def factory(self):
        return functools.partial(Toy, str(self.folder), tuple(self.names), tuple(self.sides))

    def side_jobs(self):
        return self.sides

    def run_side_job(self, name):
        if name == "boom":
            raise RuntimeError("toy side job broke on purpose")
        return {"pid": os.getpid(), "started": time.monotonic()}

    def variants(self):
        return self.names

    def requires(self, variant):
        return ["a"] if variant == "c" else []

    def build(self, variant):
        return {}

    def init_digest(self, variant, models):
        return variant

    def stages(self, variant, models):
        return []

    def evaluate(self, variant, models):
        started = time.monotonic()
        if variant == "slow":  # stands for a long training run: says where it runs, then sleeps
            tmp = self.folder / "slow.pid.tmp"
            tmp.write_text(str(os.getpid()))
            tmp.replace(self.folder / "slow.pid")  # the reader never sees a half-written file
            time.sleep(120)
        if variant == "fail":
            raise RuntimeError("toy variant broke on purpose")
        if variant == "c":
            assert (self.folder / "a.done").exists(), "c ran before a finished"
        (self.folder / f"{variant}.done").write_text("")
        return {"pid": os.getpid(), "threads": torch.get_num_threads(), "started": started, "_private": 1}

    def report(self, runs):
        return {**{v: r.result for v, r in runs.items()}, **{j: self.side_result(j) for j in self.sides}}


def test_workers_run_every_variant_in_order_after_what_it_requires(tmp_path):
    res = run(Toy(str(tmp_path)), workers=2)
    assert list(res) == ["a", "b", "c"]  # the report sees the variants in their own order
    assert all(r["threads"] == 1 for r in res.values()) and all("_private" not in r for r in res.values())
    assert all(r["pid"] != os.getpid() for r in res.values())  # they ran in the workers
    before = torch.get_num_threads()
    (tmp_path / "in").mkdir()
    inproc = run(Toy(str(tmp_path / "in")), workers=1)
    assert all(r["pid"] == os.getpid() and r["threads"] == 1 for r in inproc.values())
    assert torch.get_num_threads() == before  # the pin is undone after each variant


def test_a_failing_variant_stops_the_run_with_its_error(tmp_path):
    with pytest.raises(SystemExit, match="variant fail failed in a worker process(.|\n)*toy variant broke on purpose"):
        run(Toy(str(tmp_path), ("a", "fail", "b")), workers=2)


def test_the_parent_s_queue_threads_have_ended_when_the_run_returns(tmp_path, monkeypatch):
    """A queue feeder thread still running after the run would free the queue's named
    semaphores on a daemon thread, which an exiting interpreter can stop half-way (the
    resource tracker then warns of a leaked semaphore): every queue the run made in this
    process has no live feeder thread when it returns. The feeder is made to linger 0.3 s
    after its last write, so a run that does not wait for it fails here every time."""
    ctx = mp.get_context("spawn")
    made, make, feed = [], type(ctx).Queue, multiprocessing.queues.Queue._feed

    def recording_queue(self, *a, **k):
        q = make(self, *a, **k)
        made.append(q)
        return q

    def lingering_feed(*a, **k):
        feed(*a, **k)
        time.sleep(0.3)

    monkeypatch.setattr(type(ctx), "Queue", recording_queue)
    monkeypatch.setattr(multiprocessing.queues.Queue, "_feed", staticmethod(lingering_feed))
    run(Toy(str(tmp_path)), workers=2)
    assert len(made) == 2
    assert made[0]._thread is not None  # the parent did feed the work queue
    assert all(q._thread is None or not q._thread.is_alive() for q in made)


def test_a_side_job_runs_on_a_worker_with_no_variant_to_start(tmp_path):
    """Two workers, variants a, b and c (c waits for a): a and b start first; the side job
    goes to the first worker left with no variant to start, and the report reads its value.
    In process the report computes it when it asks."""
    res = run(Toy(str(tmp_path), sides=("ref",)), workers=2)
    assert list(res) == ["a", "b", "c", "ref"]
    assert res["ref"]["pid"] != os.getpid() and res["ref"]["pid"] in {res[v]["pid"] for v in "abc"}
    assert res["ref"]["started"] > max(res["a"]["started"], res["b"]["started"])  # no variant waited for it
    (tmp_path / "in").mkdir()
    inproc = run(Toy(str(tmp_path / "in"), sides=("ref",)), workers=1)
    assert inproc["ref"]["pid"] == os.getpid()


def test_a_failing_side_job_stops_the_run_with_its_error(tmp_path):
    with pytest.raises(SystemExit, match="side job boom failed in a worker process(.|\n)*toy side job broke on purpose"):
        run(Toy(str(tmp_path), sides=("boom",)), workers=2)


def _alive(pid: int) -> bool:
    """Whether process ``pid`` still runs (a zombie, ended but not yet reaped, does not)."""
    if Path("/proc/self").exists():  # Linux: the state field follows the parenthesised name
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except FileNotFoundError:
            return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_workers_end_when_their_parent_is_killed(tmp_path):
    """A parent killed outright (SIGKILL: none of its clean-up runs) leaves no worker behind:
    each worker ends within seconds instead of training on, unseen, on a core."""
    script = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import tasks\n"
              f"from tasks.core.experiment import run\nfrom test_parallel import Toy\n"
              f"run(Toy({str(tmp_path)!r}, ('slow', 'b')), workers=2)\n")
    parent = subprocess.Popen([sys.executable, "-c", script])
    pid_file = tmp_path / "slow.pid"
    try:
        deadline = time.monotonic() + 120
        while not pid_file.exists() and time.monotonic() < deadline and parent.poll() is None:
            time.sleep(0.2)
        assert pid_file.exists(), "the slow variant never started"
        worker = int(pid_file.read_text())
        assert worker != parent.pid and _alive(worker)
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    deadline = time.monotonic() + 20
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _alive(worker), "a worker outlived its killed parent"


def _square_job(job):
    """A pool job: sends ``job["n"]`` messages, then returns its square and its process id (or raises)."""
    from tasks.runtime.pool import send_to_parent

    if job.get("fail"):
        raise ValueError(f"job {job['n']} broke on purpose")
    for _ in range(job["n"]):
        send_to_parent(("tick", job["n"]))
    return job["n"] ** 2, os.getpid()


def test_job_pool_returns_results_in_order_with_messages_in_and_out_of_process():
    """tasks.runtime.pool: the same results, in the jobs' order, in process and on two workers; every
    message a job sends reaches on_message in both; a job's error is raised with its message."""
    from tasks.runtime.pool import job_pool, run_jobs

    jobs = [{"n": n} for n in (5, 1, 4, 0, 3)]
    got_local, got_pool = [], []
    local = run_jobs(_square_job, jobs, None, got_local.append)
    with job_pool(1) as none:
        assert none is None  # one worker: in process
    with job_pool(2) as pool:
        pooled = run_jobs(_square_job, jobs, pool, got_pool.append)
        assert [r for r, _ in pooled] == [r for r, _ in local] == [25, 1, 16, 0, 9]
        assert {p for _, p in local} == {os.getpid()} and os.getpid() not in {p for _, p in pooled}
        assert sorted(got_pool) == sorted(got_local) and len(got_local) == 13
        # the pool is reused by a second stage, and an error names the job
        with pytest.raises(ValueError, match="job 2 broke on purpose"):
            run_jobs(_square_job, [{"n": 1}, {"n": 2, "fail": True}], pool)
        assert [r for r, _ in run_jobs(_square_job, [{"n": 6}], pool)] == [36]
    with pytest.raises(ValueError, match="job 7 broke on purpose"):
        run_jobs(_square_job, [{"n": 7, "fail": True}])
