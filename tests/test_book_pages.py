"""The book's pages against its table of contents and its results: nothing announced as coming
that exists, an intro that lists every chapter, and a timing for every chapter.

The checks are those of the book's ``hevbook_pages`` extension (``book/api/_ext``), run here on
the committed pages without building the book, and on made-up pages to show that they fail.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "book" / "api" / "_ext"))

import hevbook_pages as pages  # noqa: E402  (the extension lives beside the book, not in hevbook)

TOC = ROOT / "_toc.yml"


def _source(docname: str) -> Path:
    for suffix in (".md", ".ipynb"):
        path = ROOT / f"{docname}{suffix}"
        if path.exists():
            return path
    raise FileNotFoundError(f"no page for {docname!r} of _toc.yml")


def _all_docnames() -> list[str]:
    """Every page of _toc.yml: the root, the chapters and their sections."""
    import yaml

    toc = yaml.safe_load(TOC.read_text())
    names = [toc["root"]]

    def walk(entries):
        for entry in entries or []:
            if "file" in entry:
                names.append(re.sub(r"\.(md|ipynb)$", "", entry["file"]))
            walk(entry.get("sections"))

    for part in toc.get("parts", [{"chapters": toc.get("chapters")}]):
        walk(part.get("chapters"))
    return names


def test_every_page_of_the_toc_is_walked():
    """The walk sees the chapters of every part and the sections under them (the API pages),
    not only the root."""
    names = _all_docnames()
    assert set(pages.toc_chapters(TOC)) <= set(names)
    assert "book/api/envs" in names and len(names) > len(pages.toc_chapters(TOC)) + 1


CHAPTERS = pages.toc_chapters(TOC)
TITLES = {c: pages.page_title(_source(c)) for c in CHAPTERS}


def _intro_chapter_lines(text: str) -> dict[str, str]:
    match = re.search(r"```\{hevbook-chapters\}\n(.*?)```", text, re.DOTALL)
    assert match, "the intro has no {hevbook-chapters} list"
    return pages.parse_chapter_lines(match.group(1).splitlines())


@pytest.mark.parametrize("docname", _all_docnames())
def test_no_page_announces_an_existing_chapter_as_coming(docname):
    stale = pages.stale_announcements(pages.page_markdown(_source(docname)), CHAPTERS, TITLES)
    assert not stale, f"{docname}: " + "; ".join(stale)


def test_stale_announcement_is_caught():
    # an earlier intro: chapters 6 and 7 listed as "(coming)"
    text = ("## Chapters\n\n1. {doc}`01_environments`: the three games.\n"
            "6. Results: the paper's two tables, rebuilt with several seeds (coming).\n"
            "7. Closing the loop: agents that act on the predicted map (coming).\n")
    stale = pages.stale_announcements(text, CHAPTERS, TITLES)
    assert len(stale) == 2, stale
    assert "book/06_reproducing_the_tables" in stale[0]
    assert "book/07_closing_the_loop" in stale[1]
    # by name, and "coming soon" too
    assert pages.stale_announcements("The cameras chapter (03_cameras) is coming soon.",
                                     CHAPTERS, TITLES)
    # an announcement of something the book does not have is not stale
    assert not pages.stale_announcements("A chapter on real robots is coming soon.", CHAPTERS,
                                         TITLES)


def test_intro_lists_every_chapter():
    described = _intro_chapter_lines(_source("book/intro").read_text())
    assert pages.chapter_list_problems(CHAPTERS, described) == []


def test_intro_missing_a_chapter_is_caught():
    described = _intro_chapter_lines(_source("book/intro").read_text())
    dropped = dict(described)
    del dropped["book/07_closing_the_loop"]
    problems = pages.chapter_list_problems(CHAPTERS, dropped)
    assert problems == ["chapter 'book/07_closing_the_loop' of _toc.yml is not in the chapter "
                        "list"]
    extra = {**described, "book/08_robots": "a chapter that is not in _toc.yml"}
    assert pages.chapter_list_problems(CHAPTERS, extra) == [
        "'book/08_robots' is in the chapter list but not a chapter of _toc.yml"]


def test_chapter_line_must_say_what_the_chapter_does():
    with pytest.raises(ValueError, match="book/01_environments"):
        pages.parse_chapter_lines(["book/01_environments"])


def test_intro_reads_its_verdicts_from_results():
    intro = _source("book/intro").read_text()
    assert "```{hevbook-findings}" in intro
    # the paper's tables are numbered as the paper numbers them
    assert "Table 2" in intro and "Table 3" in intro
    assert not re.search(r"Table 1\b[^.]*IoU", intro)


def test_findings_markdown_reads_the_committed_results():
    from hevbook.experiments import findings

    summaries = findings.read_summaries(str(ROOT / "results" / "experiments" / "book"))
    text = findings.findings_markdown(summaries)
    for kind, verdict in (("perception", summaries["perception"]["claim"]),
                          ("marl", summaries["marl"]["claim"])):
        assert verdict in text, kind
    # Table 2 again, the grounded model's, follows the first Table 2
    again = summaries["perception"]["report"]
    assert f"**Table 2 again, a model that localises: {again['claim']} pooled" in text
    # a row where every team timed out is told as such, not as a close comparison
    unlearned = [n for n, r in summaries["marl"]["rows"].items()
                 if r["verdict"] and findings.no_team_learned(r)]
    for name in unlearned:
        assert "no team learned the task" in text, name


@pytest.mark.parametrize("docname", CHAPTERS)
def test_every_notebook_chapter_has_a_timing_and_states_it(docname):
    path = _source(docname)
    if path.suffix != ".ipynb":
        return  # a Markdown page (the design notes, the API reference) runs nothing
    timings = pages.read_timings(ROOT / pages.TIMINGS_FILE)
    sentence = pages.runtime_sentence(timings, docname)  # a time in both profiles
    assert "`book` profile" in sentence and "`ci` profile" in sentence
    assert "```{hevbook-runtime}" in pages.page_markdown(path), \
        f"{docname} does not state its runtime at the top"


def test_runtime_of_an_unmeasured_chapter_is_an_error():
    timings = {"profiles": {p: {"machine": "m", "conditions": "idle", "seconds": {}}
                            for p in pages.PROFILES}}
    with pytest.raises(KeyError, match="book/09_new"):
        pages.runtime_sentence(timings, "book/09_new")


def test_record_merges_a_build_into_the_timings_file(tmp_path):
    build = tmp_path / "hevbook_timings.json"
    build.write_text(json.dumps({"profile": "ci", "machine": "2 CPU cores (x)",
                                 "command": "jupyter-book build", "measured": "2026-12-18",
                                 "conditions": "not recorded",
                                 "seconds": {"book/01_environments": 12.5}}))
    target = tmp_path / "timings.json"
    target.write_text(json.dumps({"profiles": {"book": {
        "machine": "m", "conditions": "idle", "seconds": {"book/01_environments": 40.0}}}}))
    merged = pages.record(build, target, conditions="idle")
    assert merged["profiles"]["ci"]["seconds"] == {"book/01_environments": 12.5}
    assert merged["profiles"]["ci"]["conditions"] == "idle"
    assert merged["profiles"]["book"]["seconds"]["book/01_environments"] == 40.0
    assert json.loads(target.read_text()) == merged
