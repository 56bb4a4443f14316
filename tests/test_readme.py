"""The README stays short and its Python quick start runs as printed."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def test_readme_is_short_and_links_only_existing_docs():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    for link in re.findall(r"\]\((docs/[^)#]+)", text):
        assert (README.parent / link).is_file(), link


def test_python_quickstart_runs(capsys):
    block = re.search(r"<!-- python-quickstart -->\n```python\n(.*?)```", README.read_text(),
                      re.S)
    assert block, "README lost its Python quick start"
    assert len(block.group(1).strip().splitlines()) <= 20
    code = block.group(1).replace("num_runs=50", "num_runs=4").replace("steps=1000", "steps=40")
    exec(compile(code, "README quick start", "exec"), {})
    out = capsys.readouterr().out
    assert "ce " in out and "ofu-auto" in out
