"""The documentation's links and the repository paths it names exist.

Which files: README.md, CHANGELOG.md, every docs/**/*.md and studies/README.md. (The study.md,
report.md and sweep.md files under studies/ are written by `coaegis study` / `coaegis sweep`
and link per-run figures that are not committed; they are not checked.)

Links: every markdown link `[text](target)` and image `![alt](target)` whose target is
relative (not `http:`, `https:`, `mailto:`, nor an anchor `#...` alone) must name an existing
file or directory, relative to the file that holds the link. The `#anchor` and `?query` parts
are stripped first.

Named paths: every span in backticks and every line of a fenced code block is split into
words; a word is checked when, stripped of surrounding punctuation and quotes, it

- starts with one of the repository's top-level folders (`benchmarks/`, `common/`, `deploy/`,
  `docs/`, `examples/`, `services/`, `studies/`, `tests/`) or is a top-level file we name
  (`README.md`, `CHANGELOG.md`, `Makefile`, `pyproject.toml`, `docker-compose.yml`), and
- is not a run-time or made-up path: it holds no glob or placeholder characters
  (`* ? [ ] { } < > $ …`), no upper-case placeholder segment (`DIR`, `RUN_DIR`, `STUDY`,
  `SWEEP_DIR`, `NEW_OUT`, ...: a path segment with no lower-case letter, other than a file
  name with an extension), no `...`, no `=`, and no `::` (a pytest node id is checked up to
  its `::`), and no segment that ends in a placeholder like `-sN`, `-sS`, `-s?`.

A word that follows an output option (`--out`, `--run-dir`, `--json`, `--keep`, `-o`) is what
the command writes, so it is not checked either (`--out studies/smd` makes that folder).

Paths under `runs/`, `/tmp`, `RUN_DIR/` and the like start with none of the folders above,
so they are not checked. A checked path must exist relative to the repository root; a
trailing `:LINE` or `:LINE-LINE` is dropped.

Also: docs/results.md is at most 300 lines, and its first 40 lines give the verdict of each
of the three cases.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

TOP_DIRS = ("benchmarks/", "common/", "deploy/", "docs/", "examples/", "services/", "studies/", "tests/")
TOP_FILES = ("README.md", "CHANGELOG.md", "Makefile", "pyproject.toml", "docker-compose.yml")


def doc_files() -> list[Path]:
    files = [ROOT / "README.md", ROOT / "CHANGELOG.md", ROOT / "studies" / "README.md"]
    files += sorted((ROOT / "docs").rglob("*.md"))
    return [f for f in files if f.exists()]


LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^\s*(```|~~~)")
BACKTICK = re.compile(r"`([^`\n]+)`")
PLACEHOLDER_CHARS = set("*?[]{}<>$…|")
OUTPUT_OPTIONS = ("--out", "--run-dir", "--json", "--keep", "-o")


def strip_code(text: str) -> tuple[str, list[str]]:
    """The text without fenced code blocks, and the code blocks' lines."""
    prose, code, fenced = [], [], False
    for line in text.splitlines():
        if FENCE.match(line):
            fenced = not fenced
            continue
        (code if fenced else prose).append(line)
    return "\n".join(prose), code


def relative_links(path: Path) -> list[str]:
    prose, _ = strip_code(path.read_text(encoding="utf-8"))
    prose = BACKTICK.sub("", prose)  # a link inside backticks is code, not a link
    out = []
    for target in LINK.findall(prose):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue
        target = target.split("#", 1)[0].split("?", 1)[0]
        if target:
            out.append(target)
    return out


def _is_placeholder_segment(seg: str) -> bool:
    if not seg:
        return False
    if re.search(r"-s[A-Z?]$", seg) or re.search(r"-s[A-Z]\b", seg):
        return True
    stem = seg.rsplit(".", 1)[0] if "." in seg[1:] else seg
    return not re.search(r"[a-z]", stem) and bool(re.search(r"[A-Z]", stem))


def candidate_path(word: str) -> str | None:
    """The repository path a word of code names, or None when it names none (see the docstring)."""
    word = word.strip().strip("\"'`,;()")
    word = word.rstrip(".:")
    if "::" in word:
        word = word.split("::", 1)[0]
    word = re.sub(r":\d+(-\d+)?$", "", word)
    if word.startswith("./"):
        word = word[2:]
    if not (word.startswith(TOP_DIRS) or word in TOP_FILES):
        return None
    if any(c in PLACEHOLDER_CHARS for c in word) or "..." in word or "=" in word:
        return None
    if any(_is_placeholder_segment(seg) for seg in word.split("/")):
        return None
    return word


def named_paths(path: Path) -> list[str]:
    text = path.read_text(encoding="utf-8")
    prose, code = strip_code(text)
    spans = BACKTICK.findall(prose) + code
    out = []
    for span in spans:
        words = re.split(r"[\s,]+", span)
        for i, word in enumerate(words):
            if i and words[i - 1] in OUTPUT_OPTIONS:
                continue
            p = candidate_path(word)
            if p is not None:
                out.append(p)
    return out


def _rel(p: Path) -> str:
    return str(p.relative_to(ROOT))


@pytest.mark.parametrize("doc", doc_files(), ids=_rel)
def test_relative_links_resolve(doc: Path) -> None:
    broken = [t for t in relative_links(doc) if not (doc.parent / t).exists()]
    assert not broken, f"{_rel(doc)}: broken links: {broken}"


@pytest.mark.parametrize("doc", doc_files(), ids=_rel)
def test_named_repository_paths_exist(doc: Path) -> None:
    missing = sorted({p for p in named_paths(doc) if not (ROOT / p).exists()})
    assert not missing, f"{_rel(doc)}: names paths that do not exist: {missing}"


def test_results_page_is_short_and_leads_with_the_verdicts() -> None:
    lines = (ROOT / "docs" / "results.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 300, f"docs/results.md has {len(lines)} lines (at most 300)"
    head = "\n".join(lines[:40]).lower()
    for case in ("spring-mass-damper", "pitch-plunge-flap", "glider"):
        assert case in head, f"the first 40 lines of docs/results.md do not name {case}"
    # one verdict per case: a table row that names the case and says who beats whom or ties
    rows = [ln for ln in lines[:40] if ln.startswith("|")]
    for case in ("spring-mass-damper", "pitch-plunge-flap", "glider"):
        row = next((r for r in rows if case in r.lower()), "")
        assert re.search(r"\bbeats\b|\bties\b|\bneither\b", row), f"no verdict for {case} in the first 40 lines"


def test_the_checker_sees_a_broken_link(tmp_path: Path) -> None:
    doc = tmp_path / "x.md"
    doc.write_text("See [the page](no/such/page.md#part) and ![fig](figures/none.png).\n"
                   "[ok](x.md) [web](https://example.org) [anchor](#here)\n"
                   "`benchmarks/no_such_benchmark.py` and `runs/whatever/summary.json`, "
                   "`studies/STUDY/RUN/config.toml`, `studies/glider/glider-gmm-sN`\n"
                   "```sh\ncoaegis study smd --out studies/new_one\npython tests/no_such_test.py::test_x\n```\n",
                   encoding="utf-8")
    assert relative_links(doc) == ["no/such/page.md", "figures/none.png", "x.md"]
    assert named_paths(doc) == ["benchmarks/no_such_benchmark.py", "tests/no_such_test.py"]
