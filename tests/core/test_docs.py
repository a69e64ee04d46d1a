"""The documentation's code runs: docs/api.md's worked example, and the README's links resolve.

The worked example is the first ```python block of docs/api.md; it asserts its own result (the
floor in the cube's shadow is darker than in the open, and lit). The README's two commands are
checked against the Makefile and .ci/run, so they stay what CI runs.
"""

from __future__ import annotations

import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _read(*parts):
    with open(os.path.join(ROOT, *parts), encoding="utf-8") as f:
        return f.read()


def test_api_worked_example_runs(tmp_path, monkeypatch, capsys):
    block = re.search(r"```python\n(.*?)```", _read("docs", "api.md"), re.S).group(1)
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    exec(compile(block, "docs/api.md", "exec"), {"__name__": "docs_api_example"})
    out = capsys.readouterr().out
    assert "converged" in out
    assert sorted(os.listdir(tmp_path / os.listdir(tmp_path)[0])) == ["lightmap_0.exr", "lightmap_1.exr"]


def test_readme_starts_with_the_commands_ci_runs():
    readme = _read("README.md")
    first_block = re.search(r"```\n(.*?)```", readme, re.S).group(1).splitlines()
    assert [line.split("#")[0].strip() for line in first_block] == ["make bake", "make test"]
    assert "make test" in _read(".ci", "run").splitlines()[-1]
    makefile = _read("Makefile")
    assert re.search(r"^bake:", makefile, re.M) and re.search(r"^test:", makefile, re.M)


def test_relative_links_in_readme_and_docs_resolve():
    pages = ["README.md", "CHANGELOG.md"] + [os.path.join("docs", f) for f in os.listdir(os.path.join(ROOT, "docs"))
                                             if f.endswith(".md")]
    missing = []
    for page in pages:
        base = os.path.dirname(os.path.join(ROOT, page))
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", _read(page)):
            if "://" in target:
                continue
            if not os.path.exists(os.path.normpath(os.path.join(base, target))):
                missing.append(f"{page}: {target}")
    assert not missing, missing
