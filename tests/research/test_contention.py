"""How OpenMP's threads wait (tasks.runtime.contention): a short spin by default, asleep at once when
other processes already use the cores at start-up, and never over the user's own setting."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tasks.runtime import contention

ROOT = Path(__file__).resolve().parents[2]
linux = pytest.mark.skipif(not Path("/proc/stat").exists(), reason="the load is read from /proc/stat (Linux)")
SPIN = "import time\nend = time.time() + 30\nwhile time.time() < end: pass\n"


def _spinner() -> subprocess.Popen:
    """A process that keeps one core busy for up to 30 s (killed by the caller)."""
    proc = subprocess.Popen([sys.executable, "-c", SPIN])
    time.sleep(0.3)  # let it start spinning before anything is measured
    return proc


def _no_policy(monkeypatch):
    """Unset the variables and the module's decision for one test; all restored afterwards
    (setenv first: delenv alone records nothing to restore for a variable that was absent)."""
    for name in (contention.VARIABLE, contention.SPIN_VARIABLE, contention._OURS):
        monkeypatch.setenv(name, "placeholder")
        monkeypatch.delenv(name)
    monkeypatch.setattr(contention, "_decision", None)


def test_busy_sets_passive_idle_does_not(monkeypatch):
    _no_policy(monkeypatch)
    assert contention.sleep_if_busy(measure=lambda: 0.1, torch_loaded=False) is None
    assert contention.VARIABLE not in os.environ
    msg = contention.sleep_if_busy(measure=lambda: 1.6, torch_loaded=False)
    assert os.environ[contention.VARIABLE] == "PASSIVE"
    assert "1.6" in msg and "PASSIVE" in msg and contention.decision() == msg
    # no spin either: libgomp would let a GOMP_SPINCOUNT override PASSIVE
    assert os.environ[contention.SPIN_VARIABLE] == "0"
    assert contention.wait_policy() == "PASSIVE, GOMP_SPINCOUNT=0"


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


def test_short_spin_unless_the_user_chose(monkeypatch):
    _no_policy(monkeypatch)
    assert contention.spin_briefly(torch_loaded=False) == contention.SHORT_SPIN
    assert os.environ[contention.SPIN_VARIABLE] == contention.SHORT_SPIN
    assert contention.wait_policy() == f"default, GOMP_SPINCOUNT={contention.SHORT_SPIN}"
    # inherited from a parent that imported tasks: still ours, so busy cores zero it
    assert contention.sleep_if_busy(measure=lambda: 1.0, torch_loaded=False) is not None
    assert os.environ[contention.SPIN_VARIABLE] == "0"
    # a PASSIVE policy (the user's or the busy check's) needs no spin count
    assert contention.spin_briefly(torch_loaded=False) is None
    assert os.environ[contention.SPIN_VARIABLE] == "0"

    _no_policy(monkeypatch)
    monkeypatch.setenv(contention.SPIN_VARIABLE, "5k")  # the user's own
    assert contention.spin_briefly(torch_loaded=False) is None
    contention.sleep_if_busy(measure=lambda: 1.0, torch_loaded=False)
    assert os.environ[contention.SPIN_VARIABLE] == "5k" and os.environ[contention.VARIABLE] == "PASSIVE"

    _no_policy(monkeypatch)
    monkeypatch.setenv(contention.VARIABLE, "")  # empty: libgomp's own default, nothing set
    assert contention.spin_briefly(torch_loaded=False) is None
    assert contention.SPIN_VARIABLE not in os.environ
    monkeypatch.delenv(contention.VARIABLE)
    assert contention.spin_briefly(torch_loaded=True) is None  # too late once torch is loaded
    assert contention.SPIN_VARIABLE not in os.environ


def test_import_tasks_sets_a_consistent_wait():
    """A fresh interpreter that imports tasks ends with one of the two documented states."""
    env = {k: v for k, v in os.environ.items()
           if k not in (contention.VARIABLE, contention.SPIN_VARIABLE, contention._OURS)}
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    code = "import tasks, torch\nfrom tasks.runtime import contention\nprint(contention.wait_policy())"
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() in (f"default, GOMP_SPINCOUNT={contention.SHORT_SPIN}", "PASSIVE, GOMP_SPINCOUNT=0"), out.stdout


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


def test_benchmark_helpers(monkeypatch, tmp_path):
    from tasks.benchmarks import contention as bc

    # the jobs' environments never carry this process's own wait settings
    monkeypatch.setenv(contention.SPIN_VARIABLE, "1000")
    monkeypatch.setenv(contention._OURS, "1000")
    monkeypatch.setenv(contention.VARIABLE, "ACTIVE")
    assert not any(k in bc.job_env(None) for k in bc._WAIT_VARS)
    env = bc.job_env("libgomp")
    assert env[contention.SPIN_VARIABLE] == "300000" and contention.VARIABLE not in env
    with pytest.raises(ValueError, match="unknown wait setting"):
        bc.job_env("ACTIVE")
    assert bc.job_env("PASSIVE")[contention.VARIABLE] == "PASSIVE"
    # a pair's finish is the later job's end, counted from the first start
    s = bc.pair_summary(first_s=100.0, second_s=90.0, stagger_s=5.0, alone_s=50.0)
    assert s["finish_s"] == 100.0 and s["vs_back_to_back"] == 1.0
    assert bc.pair_summary(80.0, 90.0, 5.0, 50.0)["finish_s"] == 95.0
    (tmp_path / "manifest.json").write_text('{"sequences": {"a": {"events_sha1": "x"}, "b": {"events_sha1": "y"}}}')
    assert bc.events_digest(tmp_path) == "x y"
