"""The README's Python examples run as written (blocks starting '# sketch' are skipped)."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)
RUNNABLE = [b for b in BLOCKS if not b.lstrip().startswith("# sketch")]


def test_readme_has_runnable_examples():
    assert len(RUNNABLE) >= 2


@pytest.mark.parametrize("index", range(len(RUNNABLE)))
def test_readme_example_runs(index, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    exec(compile(RUNNABLE[index], f"README.md python block {index}", "exec"), {})
    out = capsys.readouterr().out
    assert out.strip()  # every example prints what it shows
    for word in ("nan", "Traceback"):
        assert word not in out
