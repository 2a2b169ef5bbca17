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
    with pytest.raises(hook.ResultError, match="does not apply"):
        hook.substitute("{{ result render_cost ids :.2f }}")  # a table of figures, not a number


def test_a_figure_can_carry_its_format():
    hook = _hook()
    value = hook.lookup("tracking_speed", ["shapes", "line", "policy", "cross_track_rms_m"])
    assert hook.substitute("{{ result tracking_speed shapes line policy cross_track_rms_m :.2f }}") == f"{value:.2f}"
    assert hook.substitute("{{ result tracking_speed shapes line los success_rate :.0% }}") == \
        f"{hook.lookup('tracking_speed', ['shapes', 'line', 'los', 'success_rate']):.0%}"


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


def _blocks_module():
    import sys

    spec = importlib.util.spec_from_file_location("run_blocks", ROOT / "docs" / "run_blocks.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["run_blocks"] = mod  # its dataclass looks itself up there
    spec.loader.exec_module(mod)
    return mod


def test_every_docs_code_block_runs_in_ci_or_says_why_not(tmp_path):
    # docs/run_blocks.py (run by .ci/run) executes them; here: each block's directive parses and applies
    mod = _blocks_module()
    blocks = mod.all_blocks()
    assert len(blocks) >= 20
    runs = [b for b in blocks if b.skip is None]
    assert len(runs) >= len(blocks) // 2  # most of them run
    assert all(b.skip.strip() for b in blocks if b.skip is not None)
    # a directive that does not apply is an error, not a silent no-op
    page = tmp_path / "p.md"
    page.write_text("<!-- ci: 1_000 -> 10 -->\n```bash\necho 5\n```\n")
    with pytest.raises(ValueError, match="does not apply"):
        mod.blocks(page)
    page.write_text("<!-- ci: 5 -> 6 -->\n```bash\necho 5\n```\n<!-- ci: skip: needs a vehicle -->\n```python\nx = 1\n```\n")
    (a, b) = mod.blocks(page)
    assert a.code == "echo 6\n" and a.skip is None and b.skip == "needs a vehicle"


def _tables(text: str):
    """``(line index of the header, rows)`` of each Markdown table in ``text``."""
    lines, i = text.splitlines(), 0
    while i < len(lines):
        if lines[i].startswith("|") and i + 1 < len(lines) and lines[i + 1].startswith("|---"):
            j = i + 2
            while j < len(lines) and lines[j].startswith("|"):
                j += 1
            yield i, lines[i:j]
            i = j
        else:
            i += 1


def _typed_figures(rows: list[str]) -> list[str]:
    """Cells (past the first column, which names the row) that hold a figure not read from a result file."""
    hook, code, figure = re.compile(r"\{\{.*?\}\}"), re.compile(r"`[^`]*`"), re.compile(r"\d+\.\d+|\d+\s*%|\d+\s*°")
    cells = [c for row in rows[2:] for c in re.split(r"(?<!\\)\|", row)[1:-1][1:]]
    return [c.strip() for c in cells if figure.search(code.sub("", hook.sub("", c)))]


def test_every_results_table_reads_its_figures_from_a_result_file_or_is_marked_typed():
    # a table on a results page whose figures are typed says so (<!-- typed: ... -->, invisible), so a new typed table
    # fails here; the marked ones are what is left to turn into benchmarks/results files (issue 37)
    data, typed = [], []
    for page in sorted((ROOT / "docs" / "results").glob("*.md")):
        lines = page.read_text().splitlines()
        for start, rows in _tables(page.read_text()):
            k = start - 1
            while k >= 0 and not lines[k].strip():
                k -= 1
            marked = k >= 0 and lines[k].startswith("<!-- typed:")
            cells = _typed_figures(rows)
            if cells:
                assert marked, f"{page.name}:{start + 1}: typed figures {cells[:3]} with no result file and no marker"
                typed.append((page.name, start + 1))
            elif any("{{ result" in r for r in rows):
                assert not marked, f"{page.name}:{start + 1}: marked typed, but every figure is read from a file"
                data.append((page.name, start + 1))
    assert len(data) >= 5, data  # the model card (2), the classic trackers, tracking at matched speed, render cost
    print(f"results tables: {len(data)} read from result files, {len(typed)} typed (marked)")


def test_the_typed_table_check_sees_a_typed_figure():
    rows = ["| a | b | c |", "|---|---|---|", "| 4-DOF | {{ result x y }} | 0.5 m |", "| line | `--size 2` | ok |"]
    assert _typed_figures(rows) == ["0.5 m"]
    assert _typed_figures(rows[:3][:2] + ["| 4-DOF | {{ result x y :.2f }} | 12 |"]) == []
