"""MkDocs hook: figures on a page come from the benchmark result files, not from typing.

In a page, ``{{ result NAME KEY KEY ... }}`` is replaced by the value at that
path in ``benchmarks/results/NAME.json``'s ``figures`` (keys separated by
spaces, as they appear in the file, or a list's index; a last argument ``:SPEC``
formats it with Python's format spec, ``:.2f`` or ``:+.0%``, or ``:si`` as a
rate, ``1.92 M``), and ``{{ result_source NAME }}`` by what
produced it: the command, the commit, the date and the machine. A missing file
or key fails the build (``mkdocs build --strict`` and ``tests/test_docs.py``).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[2] / "benchmarks" / "results"
PATTERN = re.compile(r"\{\{\s*(result|result_source)\s+([^}]*?)\s*\}\}")


class ResultError(KeyError):
    pass


def load(name: str) -> dict:
    path = RESULTS / f"{name}.json"
    if not path.is_file():
        raise ResultError(f"no result file {path.name} in benchmarks/results (run its benchmark)")
    return json.loads(path.read_text())


def lookup(name: str, keys: list[str]):
    value = load(name)["figures"]
    for k in keys:
        if isinstance(value, list) and k.lstrip("-").isdigit() and -len(value) <= int(k) < len(value):
            value = value[int(k)]  # a list's item by its index (a benchmark's repeats)
        elif isinstance(value, dict) and k in value:
            value = value[k]
        else:
            raise ResultError(f"{name}.json has no figure {' '.join(keys)!r} (stopped at {k!r})")
    return value


def si(value: float) -> str:
    """A rate as the docs write it: 409, 10.6 k, 1.92 M."""
    v = float(value)
    if abs(v) >= 1e6:
        return f"{v / 1e6:.2f} M"
    if abs(v) >= 1e3:
        return f"{v / 1e3:.3g} k"
    return f"{v:.0f}"


def source(name: str) -> str:
    r = load(name)
    m = r.get("machine", {})
    commit = (r.get("commit") or "?")[:10] + (" with uncommitted changes" if r.get("uncommitted_changes") else "")
    return (f"`{r['command']}` at commit `{commit}`, {r.get('date_utc', '?')}, {m.get('cpu', '?')} "
            f"({m.get('cores', '?')} cores, {m.get('torch_threads', '?')} torch thread(s), torch {m.get('torch', '?')}), "
            f"file `benchmarks/results/{name}.json`")


def substitute(markdown: str) -> str:
    def one(match: re.Match) -> str:
        kind, args = match.group(1), match.group(2).split()
        if kind == "result_source":
            return source(args[0])
        spec = args.pop()[1:] if len(args) > 1 and args[-1].startswith(":") else None
        value = lookup(args[0], args[1:])
        if spec is not None:
            try:
                return si(value) if spec == "si" else format(value, spec)
            except (TypeError, ValueError) as exc:
                raise ResultError(f"{args[0]}.json {' '.join(args[1:])!r}: format {spec!r} does not apply to "
                                  f"{value!r} ({exc})") from None
        return f"{value:g}" if isinstance(value, float) else str(value)

    return PATTERN.sub(one, markdown)


def on_page_markdown(markdown, page, config, files):  # the MkDocs hook
    try:
        return substitute(markdown)
    except ResultError as exc:
        raise SystemExit(f"{page.file.src_path}: {exc}") from None
