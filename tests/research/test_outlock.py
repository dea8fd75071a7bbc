"""One run per output folder (tasks.core.outlock)."""
from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tasks.core import outlock

ROOT = Path(__file__).resolve().parents[2]


def _holder(folder: Path) -> subprocess.Popen:
    """A second process that claims ``folder`` and waits for a line on stdin."""
    code = textwrap.dedent(f"""
        import sys
        from tasks.core import outlock
        outlock.hold({str(folder)!r}, "test holder")
        print("held", flush=True)
        sys.stdin.readline()
    """)
    p = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_a_second_run_into_the_same_folder_stops_and_a_dead_holder_does_not_block(tmp_path):
    out = tmp_path / "run"
    p = _holder(out)
    try:
        with pytest.raises(SystemExit, match=f"{out}: another run is writing there \\(pid {p.pid} .*test holder\\)"):
            outlock.hold(out)
    finally:
        p.kill()
        p.wait()
    assert (out / ".lock").exists()  # left behind by the killed holder ...
    outlock.hold(out)  # ... and no obstacle: the kernel released its lock
    outlock.hold(out)  # re-entrant within a process
    outlock.release(out)


def test_two_experiment_runs_into_one_out(tmp_path):
    """The runner claims the experiment's output folder before any work."""
    from tasks.core.experiment import Experiment, run

    class Tiny(Experiment):
        name = "tiny"

        def __init__(self, out):
            self.out = out
            from tasks.core.engine import Dist
            self.dist = Dist()

    out = tmp_path / "o"
    p = _holder(out)
    try:
        with pytest.raises(SystemExit, match="another run is writing there"):
            run(Tiny(out))
    finally:
        p.kill()
        p.wait()


def test_the_runner_frees_the_folder_when_it_ends(tmp_path):
    from tasks.core.engine import Dist
    from tasks.core.experiment import Experiment, run

    class Empty(Experiment):
        name = "empty"

        def __init__(self, out):
            self.out, self.dist = out, Dist()

        def variants(self):
            return []

        def report(self, runs):
            return {"runs": len(runs)}

    out = tmp_path / "o"
    assert run(Empty(out)) == {"runs": 0}
    p = _holder(out)  # another process can claim it now
    p.kill()
    p.wait()
