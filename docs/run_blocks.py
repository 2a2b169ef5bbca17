"""Run the docs' code blocks, so a command or snippet on a page cannot rot: CI runs this after the tests.

    python docs/run_blocks.py [--list] [--page docs/tutorials/train-to-vehicle.md]

Every fenced ``python`` and ``bash`` block of the README and of every page under
``docs/`` runs, page by page, in the page's order, in one scratch directory per
page (so a page's later blocks see what its earlier ones wrote, as a reader's
shell would; with a copy of ``benchmarks/``, as at a checkout's root):
``python`` blocks in one namespace per page, ``bash`` blocks with ``bash -e``
and the background jobs they start stopped at the block's end.

A block can be prefixed by one HTML comment, invisible on the page:

* ``<!-- ci: skip: REASON -->``: not run, and REASON says why (it needs
  ArduSub SITL or a vehicle; it is the set-up that ``.ci/run`` runs anyway).
* ``<!-- ci: OLD -> NEW -->`` (one or more, ``;``-separated): run with the
  text OLD replaced by NEW, a smaller budget (``1_000_000 -> 4_096``).

A block with neither runs as written. Prints one line per block and a count;
exits non-zero at the first block that fails, with its page, line and output.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

DOCS = Path(__file__).resolve().parent
BLOCK = re.compile(r"(?:<!--\s*ci:\s*(?P<directive>.*?)\s*-->\s*\n)?^```(?P<lang>python|bash)\n(?P<code>.*?)^```",
                   re.S | re.M)


@dataclass
class Block:
    page: Path
    line: int
    lang: str
    code: str
    skip: str | None  # the reason, for a skipped block

    @property
    def where(self) -> str:
        return f"{self.page.relative_to(DOCS.parent)}:{self.line}"


def blocks(page: Path) -> list[Block]:
    """The page's python and bash blocks with their directives applied (module docstring)."""
    text = page.read_text()
    out = []
    for m in BLOCK.finditer(text):
        code, skip, directive = m.group("code"), None, (m.group("directive") or "").strip()
        if directive.startswith("skip:"):
            skip = directive[len("skip:"):].strip()
            if not skip:
                raise ValueError(f"{page}: a 'ci: skip:' needs its reason")
        elif directive:
            for rule in directive.split(";"):
                old, arrow, new = rule.partition("->")
                old, new = old.strip(), new.strip()
                if not arrow or not old or old not in code:
                    raise ValueError(f"{page}:{text.count(chr(10), 0, m.start()) + 1}: directive {rule!r} does not "
                                     "apply to its block (ci: skip: REASON, or ci: OLD -> NEW with OLD in the block)")
                code = code.replace(old, new)
        line = text.count("\n", 0, m.start("code"))
        out.append(Block(page, line, m.group("lang"), code, skip))
    return out


def pages() -> list[Path]:
    """The README (its tour is the docs' first page on PyPI and GitHub) and every page under docs/."""
    return [DOCS.parent / "README.md"] + [p for p in sorted(DOCS.rglob("*.md")) if "_griffe" not in p.parts]


def all_blocks() -> list[Block]:
    return [b for page in pages() for b in blocks(page)]


def _run_bash(code: str, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    # background jobs (a served test vehicle) are stopped when the block ends, as a reader's Ctrl-C would
    script = "set -e\ntrap 'kill $(jobs -p) 2>/dev/null || true' EXIT\n" + code
    return subprocess.run(["bash", "-c", script], cwd=cwd, env=env, capture_output=True, text=True, timeout=1800)


def run(selected: list[Block]) -> int:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    bindir = str(Path(sys.executable).parent)  # this interpreter's torchsub first on PATH
    env["PATH"] = bindir + os.pathsep + env.get("PATH", "")
    ran = skipped = 0
    by_page: dict[Path, list[Block]] = {}
    for b in selected:
        by_page.setdefault(b.page, []).append(b)
    for page, page_blocks in by_page.items():
        with tempfile.TemporaryDirectory(prefix="docs-") as tmp:
            # the pages run `python benchmarks/X.py` from a checkout's root: a copy, so that what a benchmark writes
            # (its result file under benchmarks/results) lands in the scratch directory, not in the checkout
            shutil.copytree(DOCS.parent / "benchmarks", Path(tmp) / "benchmarks",
                            ignore=shutil.ignore_patterns("__pycache__"))
            namespace: dict = {"__name__": "__docs__"}
            for b in page_blocks:
                if b.skip is not None:
                    skipped += 1
                    print(f"skip  {b.where}: {b.skip}", flush=True)
                    continue
                t0 = time.perf_counter()
                if b.lang == "bash":
                    out = _run_bash(b.code, Path(tmp), env)
                    ok, log = out.returncode == 0, (out.stdout + out.stderr)[-4000:]
                else:
                    cwd = os.getcwd()
                    os.chdir(tmp)
                    try:
                        exec(compile(b.code, b.where, "exec"), namespace)  # noqa: S102 (the docs' own snippets)
                        ok, log = True, ""
                    except Exception as exc:  # noqa: BLE001 (reported with its page and line)
                        ok, log = False, f"{type(exc).__name__}: {exc}"
                    finally:
                        os.chdir(cwd)
                if not ok:
                    print(f"FAIL  {b.where} ({b.lang})\n{log}", flush=True)
                    return 1
                ran += 1
                print(f"ok    {b.where} ({b.lang}, {time.perf_counter() - t0:.1f} s)", flush=True)
    print(f"docs blocks: {ran} ran, {skipped} skipped (each with its reason), {ran + skipped} in all")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--list", action="store_true", help="list the blocks and their directives; run nothing")
    ap.add_argument("--page", type=Path, action="append", help="only these pages")
    args = ap.parse_args(argv)
    selected = all_blocks()
    if args.page:
        wanted = {p.resolve() for p in args.page}
        selected = [b for b in selected if b.page.resolve() in wanted]
    if args.list:
        for b in selected:
            print(f"{b.where} {b.lang} {'skip: ' + b.skip if b.skip else 'runs'}")
        return 0
    import torch

    torch.set_num_threads(1)
    return run(selected)


if __name__ == "__main__":
    raise SystemExit(main())
