"""Commands register themselves: a module with an add_parser is a command, no list is edited."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tasks.core.commands import TASKS, command_modules

ROOT = Path(__file__).resolve().parents[2]


def test_every_command_module_is_found_and_the_benchmarks_are_apart():
    found = command_modules(exclude=("benchmarks",))
    for name in ("tasks.experiments.registration.run", "tasks.experiments.generalisation.flow", "tasks.reports.report",
                 "tasks.synthetic.cli", "tasks.data.cli", "tasks.repro.kernel_trace"):
        assert name in found
    assert not any(n.startswith("tasks.benchmarks") for n in found)
    bench = command_modules(TASKS / "benchmarks")
    assert "tasks.benchmarks.layer" in bench and "tasks.benchmarks.tensorize" in bench


def test_a_new_module_with_add_parser_becomes_a_command(tmp_path):
    pkg = tmp_path / "tasks" / "experiments"
    pkg.mkdir(parents=True)
    (pkg / "newthing.py").write_text("def add_parser(sub):\n    pass\n")
    (pkg / "helper.py").write_text("def helper():\n    '''mentions add_parser( but defines none'''\n")
    assert command_modules(tmp_path / "tasks") == ["tasks.experiments.newthing"]


def test_the_library_benchmarks_import_only_ep2t():
    """layer, compiled, tensorize and gpu reach no research module but this folder's helpers and the
    run environment's (instruction set, core contention, a result file's provenance)."""
    code = ("import sys; import tasks.benchmarks.layer, tasks.benchmarks.compiled, tasks.benchmarks.tensorize, "
            "tasks.benchmarks.gpu; bad = sorted(m for m in sys.modules if (m.startswith('tasks.') or m.startswith('adapters')) "
            "and not m.startswith('tasks.benchmarks') and m not in ('tasks.runtime', 'tasks.runtime.isa', "
            "'tasks.runtime.contention', 'tasks.runtime.provenance')); print(bad)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out
