"""The README's Python example runs as written."""

import contextlib
import io as text_io
import re
import shutil
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_readme_python_example_runs(scan_inputs, tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", (REPO / "README.md").read_text(), re.DOTALL)
    assert len(blocks) == 1, "the README has one Python example"
    shutil.copy(scan_inputs["scan"], tmp_path / "scan.ply")
    shutil.copy(scan_inputs["template"], tmp_path / "template.ply")
    monkeypatch.chdir(tmp_path)
    printed = text_io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(blocks[0], "README.md", "exec"), {"__name__": "__readme__"})
    assert "scan points matched" in printed.getvalue()
