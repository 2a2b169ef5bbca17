"""The docs: every figure a page reads from a result file exists, the README stays a README."""

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _hook():
    spec = importlib.util.spec_from_file_location("results_hook", ROOT / "docs" / "hooks" / "results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_result_figure_on_a_page_has_its_file_and_key():
    hook = _hook()
    pages = sorted((ROOT / "docs").rglob("*.md"))
    used = 0
    for page in pages:
        text = page.read_text()
        used += len(hook.PATTERN.findall(text))
        out = hook.substitute(text)  # raises on a missing file or key
        assert "{{ result" not in out, page
    assert used > 0
    for path in sorted(hook.RESULTS.glob("*.json")):  # each file says what produced it
        record = __import__("json").loads(path.read_text())
        assert {"command", "commit", "date_utc", "machine", "figures"} <= set(record), path.name


def test_a_missing_result_fails_loudly():
    hook = _hook()
    with pytest.raises(hook.ResultError, match="no result file"):
        hook.substitute("{{ result no_such_benchmark x }}")
    with pytest.raises(hook.ResultError, match="no figure"):
        hook.substitute("{{ result render_cost ids no-such-id frame_ms }}")


def test_the_readme_is_short_and_its_links_resolve():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", readme):
        if not target.startswith("http"):
            assert (ROOT / target).exists(), target


def test_the_task_pages_pictures_exist():
    for page in sorted((ROOT / "docs" / "envs").glob("*.md")):
        for image in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", page.read_text()):
            assert (page.parent / image).is_file(), (page.name, image)
