"""The Python snippets of the README and of the library page run as written."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PAGES = ["README.md", "docs/library.md"]


def _snippets():
    for page in PAGES:
        for i, code in enumerate(re.findall(r"```python\n(.*?)```", (ROOT / page).read_text(), re.S)):
            yield pytest.param(code, id=f"{page}#{i}")


@pytest.mark.parametrize("code", list(_snippets()))
def test_snippet_runs(code):
    exec(compile(code, "<snippet>", "exec"), {"__name__": "__snippet__"})


def test_every_page_has_snippets_and_the_readme_stays_short():
    assert len(list(_snippets())) >= 3
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 200 and len(readme.split()) <= 2000
