"""Progress off a terminal: plain lines at a fixed interval instead of a silent tqdm."""
from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

from tasks.runtime.progress import PlainProgress, progress

ROOT = Path(__file__).resolve().parents[2]


def test_plain_progress_lines():
    buf = io.StringIO()
    with PlainProgress(10, "work", unit="step", interval=0.0, stream=buf) as bar:
        for _ in range(4):
            bar.update(1)
        bar.set_postfix(loss="0.5")
        bar.update(1)
    lines = buf.getvalue().splitlines()
    assert len(lines) == 6  # one per update (interval 0) and one at the end
    assert lines[0].startswith("work: 1/10 step (10%)") and "step/s" in lines[0] and "s left" in lines[0]
    assert lines[-1].startswith("work: 5/10 step (50%)") and lines[-1].endswith("loss=0.5")
    quiet = io.StringIO()
    with PlainProgress(10, "work", interval=3600.0, stream=quiet) as bar:
        bar.update(3)
    assert quiet.getvalue().count("\n") == 1  # only the closing line within the interval


def test_progress_is_plain_when_stderr_is_not_a_terminal():
    assert isinstance(progress(3, "x"), PlainProgress)  # pytest captures stderr: not a terminal


def test_a_command_prints_progress_in_a_log(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT), EP2T_PROGRESS_INTERVAL="0")
    r = subprocess.run([sys.executable, "-m", "tasks", "synth", "--preset", "recognition", "--tiny", "--out", str(tmp_path)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-1000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("N-Caltech101-like:")]
    assert len(lines) >= 3 and "sample/s" in lines[0]
