"""The documents the code cites are part of the repository.

Every `docs/<path>` named in the sources (src/, benchmarks/, scripts/, tests/, README.md) must exist in the repo;
a quoted section after it (`docs/method.md, "Training"`) or a step (`docs/method.md step 3`) must be a
heading of that document; relative links between the docs must resolve; and nothing may point at files
that only exist outside a clone (`../shared/...`, `/work/shared/...`).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = {".py", ".md", ".sh", ".txt", ".toml", ".cfg", ".yaml", ".yml", ".ini"}
SKIP_DIRS = {"__pycache__", ".git", ".venv", "build", ".pytest_cache"}

# `docs/<path>` not inside another path (so "bop_toolkit/docs/x.md" is not ours), optionally followed by
# a quoted section name or a step number: docs/method.md, "Evaluation protocols" | docs/method.md step 1
DOC_REF = re.compile(
    r"(?<![\w./-])docs/((?:[\w.-]+/)*[\w.-]*\w)"
    r'(?:[,:]?\s*(?:"([^"\n]+)"|steps?\s+(\d+)(?:\s*-\s*(\d+))?))?'
)
MD_LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
# Paths that exist on the authors' machine but not in a user's clone.
OUTSIDE = re.compile(r"(?:\.\./)+shared\b|/work/shared\b|(?<![\w-])shared/(?:docs|paper)/")
OUTSIDE_SRC = re.compile(r"(?<![\w.])\.\./|(?<![\w.])/work/")  # src/ must not leave the repo at all


def _text_files(*tops: str):
    for top in tops:
        p = ROOT / top
        if p.is_file():
            yield p
            continue
        for f in sorted(p.rglob("*")):
            rel = f.relative_to(ROOT).parts
            if any(part in SKIP_DIRS or part.endswith(".egg-info") for part in rel):
                continue
            if f.is_file() and f.suffix in TEXT_SUFFIXES:
                yield f


def _read(f: Path) -> str:
    return f.read_text(encoding="utf-8", errors="replace")


def _refs():
    """(file, line number, doc path, section or None, (first, last) step or None) for every docs/ mention."""
    out = []
    for f in _text_files("src", "benchmarks", "scripts", "tests", "README.md"):
        if f == Path(__file__).resolve():
            continue
        for n, line in enumerate(_read(f).splitlines(), 1):
            for m in DOC_REF.finditer(line):
                steps = None
                if m.group(3):
                    steps = (int(m.group(3)), int(m.group(4) or m.group(3)))
                out.append((f.relative_to(ROOT), n, m.group(1), m.group(2), steps))
    return out


def _headings(doc: Path) -> list[str]:
    heads = []
    in_code = False
    for line in _read(doc).splitlines():
        if line.startswith("```"):
            in_code = not in_code
        elif not in_code and line.startswith("#"):
            heads.append(line.lstrip("#").strip().replace("`", "").lower())
    return heads


def test_sources_cite_docs():
    """The check below has something to check: the sources do cite method.md and bop.md."""
    cited = {r[2] for r in _refs()}
    assert {"method.md", "bop.md", "architecture.md"} <= cited, cited


def test_every_cited_doc_exists():
    missing = [f"{f}:{n}: docs/{p}" for f, n, p, _, _ in _refs() if not (ROOT / "docs" / p).is_file()]
    assert not missing, "cited docs missing from the repository:\n" + "\n".join(missing)


def test_cited_sections_and_steps_exist():
    bad = []
    for f, n, p, section, steps in _refs():
        doc = ROOT / "docs" / p
        if not doc.is_file() or doc.suffix != ".md" or (section is None and steps is None):
            continue
        heads = _headings(doc)
        if section is not None and not any(h == section.lower() or h.startswith(section.lower()) for h in heads):
            bad.append(f'{f}:{n}: docs/{p} has no section "{section}"')
        if steps is not None:
            for k in range(steps[0], steps[1] + 1):
                if not any(re.match(rf"step {k}\b", h) for h in heads):
                    bad.append(f"{f}:{n}: docs/{p} has no heading 'Step {k}'")
    assert not bad, "\n".join(bad)


def test_method_doc_has_the_forward_steps():
    """SCFlow.forward numbers its stages 1..7 in comments; docs/method.md has a heading for each."""
    code = _read(ROOT / "src" / "scflow" / "model" / "scflow.py")
    steps = sorted({int(k) for k in re.findall(r"^\s*# (\d+)\. ", code, re.M)})
    assert steps == list(range(1, len(steps) + 1)) and len(steps) >= 7, steps
    heads = _headings(ROOT / "docs" / "method.md")
    for k in steps:
        assert any(re.match(rf"step {k}\b", h) for h in heads), f"docs/method.md lacks 'Step {k}'"


def test_links_between_docs_resolve():
    bad = []
    for f in _text_files("docs", "README.md"):
        if f.suffix != ".md":
            continue
        for n, line in enumerate(_read(f).splitlines(), 1):
            for m in MD_LINK.finditer(line):
                target = m.group(1)
                if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, mailto:, ...
                    continue
                if not (f.parent / target).resolve().exists():
                    bad.append(f"{f.relative_to(ROOT)}:{n}: link to {target}")
    assert not bad, "broken links:\n" + "\n".join(bad)


@pytest.mark.parametrize(
    "tops, pattern",
    [
        (("src",), OUTSIDE_SRC),
        (("src", "benchmarks", "scripts", "docs", "README.md", "tests"), OUTSIDE),
    ],
)
def test_no_paths_outside_the_repository(tops, pattern):
    bad = []
    for f in _text_files(*tops):
        if f == Path(__file__).resolve():
            continue
        for n, line in enumerate(_read(f).splitlines(), 1):
            m = pattern.search(line)
            if m:
                bad.append(f"{f.relative_to(ROOT)}:{n}: {m.group(0)!r} in {line.strip()[:100]}")
    assert not bad, "references to files outside the repository:\n" + "\n".join(bad)
