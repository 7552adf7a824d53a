"""Every document the project cites is one a reader has.

A docstring, comment, chapter or note may send the reader to another document: a design-notes
section of the book, the README, a results table. Such a citation is only useful when the
document ships with the project. These tests walk the tracked text files (``git ls-files``) and
fail on a citation of a document that no tracked file is, naming the file and the line:

* a document's file name (``<name>.md``, ``.rst``, ``.tex``, ``.pdf``, ``.ipynb``) that
  is neither the path nor the file name of a tracked file (from the directory of the citing
  file, from the root, or anywhere: ``table2.md`` matches ``results/.../table2.md``);
* a section of a named document, "<NAME> section 3", "<NAME>.md, section 3" or "section 3
  of <NAME>.md", where <NAME> is an all-capitals name of four or more letters, such as a
  specification's, with no tracked file of that name. (Plain-text names, ``.txt``, are left out:
  the project's commands and tests write such files, which are no citations.)

Citations of papers (``{cite:p}`` keys in ``book/references.bib``), of public projects and of the
book's own sections (``:ref:`` and MyST anchors, which the book build checks with ``-n``) are
not file names, so they are not matched here.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path, PurePosixPath

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: extensions of the files that are read as text (tracked files of other kinds are data)
TEXT_SUFFIXES = {".py", ".md", ".ipynb", ".yml", ".yaml", ".toml", ".txt", ".cfg", ".ini",
                 ".bib", ".sh", ".rst", ".gitignore", ""}
#: a document's file name, as prose cites one
_DOCUMENT = re.compile(r"(?<![\w/.-])((?:[\w.-]+/)*[\w-][\w.-]*\.(?:md|rst|tex|pdf|ipynb))\b")
#: "<NAME> section 3", "<NAME>.md, section 3", "<NAME> sections 3 and 4"
_NAME_SECTION = re.compile(r"\b([A-Z][A-Z0-9_]{3,})(\.[a-z]{2,5})?,?\s+(?:sections?|§)\s*\d")
#: "section 3 of <NAME>" or "section 3 of <NAME>.md"
_SECTION_OF = re.compile(r"\bsections?\s+\d+(?:\.\d+)*\s+of\s+(?:the\s+)?([A-Z][A-Z0-9_]{3,})"
                         r"(\.[a-z]{2,5})?\b")


def tracked_files(root: Path = ROOT) -> list[str]:
    """The paths git tracks under ``root``, relative to it."""
    out = subprocess.run(["git", "ls-files", "-z"], cwd=root, capture_output=True, check=True)
    return [p for p in out.stdout.decode().split("\0") if p]


def read_text(root: Path, path: str) -> str | None:
    """The file's text, or None for a file that is not text (by suffix, encoding or a NUL)."""
    if PurePosixPath(path).suffix not in TEXT_SUFFIXES:
        return None
    try:
        text = (root / path).read_text(encoding="utf-8")
    except (UnicodeDecodeError, FileNotFoundError, IsADirectoryError):
        return None
    return None if "\0" in text else text


def missing_citations(texts: dict[str, str], tracked: list[str]) -> list[str]:
    """Citations of documents that are not among the tracked files.

    Args:
        texts: ``{path: text}`` of the files to read.
        tracked: the tracked paths (relative to the root, ``/``-separated).

    Returns:
        One ``"path:line: cites 'NAME', which ..."`` line per citation, in file and line order.
    """
    paths = set(tracked)
    names = {PurePosixPath(p).name for p in tracked}
    stems = {PurePosixPath(p).stem for p in tracked} | names

    def exists(cited: str, citing: str) -> bool:
        here = PurePosixPath(citing).parent
        candidates = {cited.lstrip("./"), str(PurePosixPath(here, cited))}
        return bool(candidates & paths) or PurePosixPath(cited).name in names

    problems = []
    for path in sorted(texts):
        for number, line in enumerate(texts[path].splitlines(), 1):
            reported = set()  # one report per cited name and line
            for match in _DOCUMENT.finditer(line):
                cited = match.group(1)
                if not exists(cited, path) and cited not in reported:
                    reported.add(cited)
                    problems.append(f"{path}:{number}: cites {cited!r}, which is no file of the "
                                    "project")
            for pattern in (_NAME_SECTION, _SECTION_OF):
                for match in pattern.finditer(line):
                    name, suffix = match.group(1), match.group(2) or ""
                    if name + suffix in stems or name in stems or name + suffix in reported:
                        continue
                    reported.add(name + suffix)
                    problems.append(f"{path}:{number}: cites a section of {name + suffix!r}, "
                                    "which is no file of the project")
    return list(dict.fromkeys(problems))


def test_every_cited_document_is_in_the_project():
    tracked = tracked_files()
    texts = {p: t for p in tracked if (t := read_text(ROOT, p)) is not None}
    assert len(texts) > 50, f"only {len(texts)} text files found: is this a git checkout?"
    problems = missing_citations(texts, tracked)
    assert not problems, ("citations of documents the project does not contain (cite the "
                          "design notes' section, a paper or a public project instead):\n"
                          + "\n".join(problems))


# The names below are made up at run time, so that this file itself cites nothing missing.
GONE = "SPEC" + "SHEET"


@pytest.mark.parametrize("line, cited", [
    (f"a constant (see {GONE}.md section 3)", f"{GONE}.md"),
    (f"the rule of {GONE} section 10 and more", GONE),
    (f"as section 4 of {GONE}.md says", f"{GONE}.md"),
    (f"# {GONE}.md, sections 6 and 7", f"{GONE}.md"),
    ("the notes in docs/gone" + ".rst", "docs/gone" + ".rst"),
])
def test_a_missing_document_is_reported_with_its_file_and_line(line, cited):
    texts = {"pkg/mod.py": "first line\n" + line + "\n", "README.md": "see README.md\n"}
    problems = missing_citations(texts, ["pkg/mod.py", "README.md"])
    assert problems and all(p.startswith("pkg/mod.py:2: cites") for p in problems), problems
    assert any(repr(cited) in p for p in problems), (cited, problems)


@pytest.mark.parametrize("line", [
    "see README.md and results/marl/table3.md",  # tracked, by path and by file name
    "the chapter book/intro.md, section 2 of the paper",  # a paper's section is no file
    "(:ref:`design notes <design-push-block>`; Cohen et al. 2022)",  # the book's own section
    "HEV-CVT section 3 of README.md",  # a section of a tracked file
    "a value of 0.5 in a config.yml",  # not a document suffix
])
def test_a_citation_of_a_document_the_project_has_is_accepted(line):
    tracked = ["README.md", "book/intro.md", "results/marl/table3.md", "pkg/mod.py"]
    assert missing_citations({"pkg/mod.py": line + "\n"}, tracked) == []
