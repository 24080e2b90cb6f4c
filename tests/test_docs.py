"""The user and maintainer docs stay short, timeless and true: their size, no history, and the README's
Python example run against a real server with the bundled model."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = {"README.md": 300, "DEVELOPERS.md": 200}
HISTORY = re.compile(r"\bsessions? \d|git show", re.IGNORECASE)


@pytest.mark.parametrize("name", sorted(DOCS))
def test_docs_are_short_and_speak_of_no_history(name):
    text = (ROOT / name).read_text()
    assert text.count("\n") <= DOCS[name]
    assert [line for line in text.splitlines() if HISTORY.search(line)] == []


def test_the_history_pattern_finds_history():
    assert HISTORY.search("measured in session 35") and HISTORY.search("`git show 204c6e2:README.md`")
    assert not HISTORY.search("echotrack train --out runs/edge")


def test_every_relative_link_of_the_docs_resolves():
    for name in (*DOCS, "docs/ARCHITECTURE.md", "docs/performance.md", "docs/model-history.md"):
        path = ROOT / name
        for target in re.findall(r"\]\(([^)#]+)\)", path.read_text()):
            if not target.startswith(("http://", "https://")):
                assert (path.parent / target).exists(), f"{name}: broken link {target}"


def readme_python_example() -> str:
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.DOTALL)
    assert len(blocks) == 1, "the README has one Python example"
    return blocks[0]


@pytest.mark.slow
def test_the_readme_python_example_tracks_the_demo_clip_on_a_live_server(monkeypatch):
    from echotrack.engine import Engine
    from echotrack.models import DEFAULT_DIR
    from service.app import create_app
    from service.settings import Settings
    from service.testing import serve_in_thread

    code = readme_python_example()
    assert "http://127.0.0.1:8000" in code
    monkeypatch.chdir(ROOT)  # the example names the bundled clip by its path in the repository
    engine = Engine(DEFAULT_DIR, threads=2)
    with serve_in_thread(create_app(Settings(), engine=engine)) as url:
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(code.replace("http://127.0.0.1:8000", url), "README.md", "exec"), {})
    lines = out.getvalue().splitlines()
    frames = sorted((DEFAULT_DIR / "demo" / "frames").glob("*.png"))
    assert [int(line.split()[0]) for line in lines] == list(range(len(frames)))
    assert sum("track_id" in line for line in lines) > len(frames) // 4  # the referred cars are found
