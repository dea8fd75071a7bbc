"""Busy cores at start-up (tasks.contention): OpenMP's waiting threads are set to sleep only
when other processes already use the cores, and never over the user's own setting."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tasks import contention

ROOT = Path(__file__).resolve().parents[1]
linux = pytest.mark.skipif(not Path("/proc/stat").exists(), reason="the load is read from /proc/stat (Linux)")
SPIN = "import time\nend = time.time() + 30\nwhile time.time() < end: pass\n"


def _spinner() -> subprocess.Popen:
    """A process that keeps one core busy for up to 30 s (killed by the caller)."""
    proc = subprocess.Popen([sys.executable, "-c", SPIN])
    time.sleep(0.3)  # let it start spinning before anything is measured
    return proc


def _no_policy(monkeypatch):
    """Unset the variable and the module's decision for one test; both restored afterwards
    (setenv first: delenv alone records nothing to restore for a variable that was absent)."""
    monkeypatch.setenv(contention.VARIABLE, "placeholder")
    monkeypatch.delenv(contention.VARIABLE)
    monkeypatch.setattr(contention, "_decision", None)


def test_busy_sets_passive_idle_does_not(monkeypatch):
    _no_policy(monkeypatch)
    assert contention.sleep_if_busy(measure=lambda: 0.1, torch_loaded=False) is None
    assert contention.VARIABLE not in os.environ
    msg = contention.sleep_if_busy(measure=lambda: 1.6, torch_loaded=False)
    assert os.environ[contention.VARIABLE] == "PASSIVE"
    assert "1.6" in msg and "PASSIVE" in msg and contention.decision() == msg
    assert contention.wait_policy() == "PASSIVE"


def test_users_setting_and_loaded_torch_are_left_alone(monkeypatch):
    _no_policy(monkeypatch)
    monkeypatch.setenv(contention.VARIABLE, "ACTIVE")
    assert contention.sleep_if_busy(measure=lambda: 2.0, torch_loaded=False) is None
    assert os.environ[contention.VARIABLE] == "ACTIVE"
    monkeypatch.delenv(contention.VARIABLE)
    # torch loaded: OpenMP has read its policy already, setting it now would claim an effect it has not
    assert contention.sleep_if_busy(measure=lambda: 2.0, torch_loaded=True) is None
    assert contention.VARIABLE not in os.environ
    # an unreadable load changes nothing
    assert contention.sleep_if_busy(measure=lambda: None, torch_loaded=False) is None
    assert contention.wait_policy() == "default" and contention.decision() is None


@linux
def test_measured_load_sees_a_busy_process():
    n_cpu = os.cpu_count() or 1
    proc = _spinner()
    try:
        used = contention.others_cores(window_s=0.5)
    finally:
        proc.kill()
        proc.wait()
    assert used is not None and 0.0 <= used <= n_cpu
    assert used >= 0.5, f"a spinning process used {used:.2f} cores by /proc/stat"


def _tasks_stderr(**env_extra) -> str:
    env = {k: v for k, v in os.environ.items() if k != contention.VARIABLE}
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(env_extra)
    out = subprocess.run([sys.executable, "-m", "tasks", "benchmark", "tensorize", "--help"], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    return out.stderr


@linux
def test_cli_says_so_beside_a_busy_process_and_not_over_the_users_setting():
    proc = _spinner()
    try:
        busy = _tasks_stderr()
        chosen = _tasks_stderr(**{contention.VARIABLE: "ACTIVE"})
    finally:
        proc.kill()
        proc.wait()
    assert "OMP_WAIT_POLICY=PASSIVE set" in busy, busy
    assert "OMP_WAIT_POLICY=PASSIVE set" not in chosen, chosen
