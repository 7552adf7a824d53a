"""Pages that cannot go stale: directives that write what the book's pages would otherwise
repeat by hand, from the files that hold it.

Loaded by ``hevbook_autodoc`` (the book's local extension, ``_config.yml``). Four directives:

``{hevbook-chapters}``
    The intro's chapter list, read from ``_toc.yml``. Its content gives one line per chapter,
    ``book/01_environments: what the chapter does``; a chapter of the table of contents without
    a line, or a line for a page that is not a chapter, is a build warning (``-W``: an error).
``{hevbook-findings}``
    The book's verdicts on the paper's Table 2 and Table 3 and on the closed loop, written by
    :func:`hevbook.experiments.findings.findings_markdown` from the committed summaries
    (argument: the results directory, default ``results/experiments/book``).
``{hevbook-runtime}``
    One line at the top of a chapter: how long the chapter takes to run in the ``book`` and the
    ``ci`` profiles, from the timings file ``results/book_timings.json``.
``{hevbook-timings}``
    The table of every chapter's measured time in both profiles, with the machine.

Every build also writes the execution time of each executed notebook (from myst-nb) to
``<outdir>/hevbook_timings.json``; ``python book/api/_ext/hevbook_pages.py record
_build/html/hevbook_timings.json`` merges such a file into ``results/book_timings.json``, so
the page's figures come from a build, not from a hand.

The timings file: ``{"profiles": {PROFILE: {"machine", "conditions", "command", "measured",
"seconds": {docname: seconds}}}}``, one entry per profile; ``conditions`` says whether the
machine was idle and where a figure did not come from a build.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import re
import sys
from pathlib import Path

#: where the timings live, from the book's root.
TIMINGS_FILE = "results/book_timings.json"
#: the profiles a chapter's runtime line names, in order.
PROFILES = ("book", "ci")
#: words that announce a page as still to be written.
COMING = re.compile(r"\(coming\)|coming soon|coming later|\bto come\b|not written yet|"
                    r"\bforthcoming\b", re.IGNORECASE)


def toc_parts(toc_path) -> list[tuple[str, bool, list[str]]]:
    """The parts of a Jupyter Book ``_toc.yml``: ``(caption, numbered, chapters)`` each, the
    chapters as docnames in order (sections under a chapter are not chapters). A table of
    contents without parts is one part without a caption.

    Args:
        toc_path: the ``_toc.yml`` file.

    Raises:
        ValueError: when the file has neither ``chapters`` nor ``parts``.
    """
    import yaml

    with open(toc_path) as f:
        toc = yaml.safe_load(f)
    if "parts" in toc:
        parts = [(p.get("caption", ""), bool(p.get("numbered", False)), p.get("chapters", []))
                 for p in toc["parts"]]
    elif isinstance(toc.get("chapters"), list):
        parts = [("", bool(toc.get("options", {}).get("numbered", False)), toc["chapters"])]
    else:
        raise ValueError(f"{toc_path}: no 'chapters' or 'parts' in the table of contents")
    return [(caption, numbered,
             [re.sub(r"\.(md|ipynb)$", "", e["file"]) for e in entries if "file" in e])
            for caption, numbered, entries in parts]


def toc_chapters(toc_path) -> list[str]:
    """The chapters of a Jupyter Book ``_toc.yml``, of every part, in order (:func:`toc_parts`).

    Args:
        toc_path: the ``_toc.yml`` file.
    """
    return [c for _, _, chapters in toc_parts(toc_path) for c in chapters]


def parse_chapter_lines(lines) -> dict[str, str]:
    """``{docname: description}`` from the ``{hevbook-chapters}`` content lines.

    Raises:
        ValueError: for a line that is not ``docname: description``.
    """
    out = {}
    for line in lines:
        if not line.strip():
            continue
        name, sep, text = line.partition(":")
        if not sep or not name.strip() or not text.strip():
            raise ValueError(f"chapter line {line!r} is not 'book/NN_name: description'")
        out[name.strip()] = text.strip()
    return out


def chapter_list_problems(chapters: list[str], described: dict[str, str]) -> list[str]:
    """What is wrong with a chapter list against the table of contents: each chapter without a
    line, and each line for a page that is not a chapter.

    Args:
        chapters: :func:`toc_chapters`.
        described: :func:`parse_chapter_lines`.
    """
    problems = [f"chapter {c!r} of _toc.yml is not in the chapter list" for c in chapters
                if c not in described]
    problems += [f"{c!r} is in the chapter list but not a chapter of _toc.yml" for c in described
                 if c not in chapters]
    return problems


def stale_announcements(text: str, chapters: list[str], titles: dict[str, str]) -> list[str]:
    """The passages of a page that announce as coming something the book already has.

    A passage (a paragraph or a list item) is stale when it holds an announcing word
    (:data:`COMING`) and names a chapter of the table of contents: by its file name, its title,
    "chapter N" or a list number N for one of the first ``len(chapters)`` chapters.

    Args:
        text: the page's Markdown (a notebook's markdown cells joined).
        chapters: :func:`toc_chapters`.
        titles: docname -> the chapter's title.

    Returns:
        One line per stale passage, the passage shortened.
    """
    out = []
    passages = re.split(r"\n\s*\n|\n(?=\s*(?:\d+\.|[-*])\s)", text)
    for passage in passages:
        if not COMING.search(passage):
            continue
        named = []
        for k, docname in enumerate(chapters, 1):
            stem = docname.rsplit("/", 1)[-1]
            title = titles.get(docname, "")
            if (stem in passage or (title and title.lower() in passage.lower())
                    or re.search(rf"\bchapters? {k}\b", passage, re.IGNORECASE)
                    or re.match(rf"\s*{k}\.\s", passage)):
                named.append(docname)
        if named:
            short = " ".join(passage.split())[:120]
            out.append(f"announces {', '.join(named)} as coming, which exists: {short!r}")
    return out


def page_markdown(path) -> str:
    """The Markdown of a page: a ``.md`` file as it is, a notebook's markdown cells joined."""
    path = Path(path)
    if path.suffix == ".ipynb":
        cells = json.loads(path.read_text())["cells"]
        return "\n\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "markdown")
    return path.read_text()


def page_title(path) -> str:
    """A page's first Markdown heading, or "" without one."""
    match = re.search(r"^#\s+(.+)$", page_markdown(path), re.MULTILINE)
    return match.group(1).strip() if match else ""


def read_timings(path) -> dict:
    """The timings file (:data:`TIMINGS_FILE`), checked.

    Raises:
        FileNotFoundError: without the file.
        ValueError: for a profile entry without ``machine`` or ``seconds``.
    """
    with open(path) as f:
        timings = json.load(f)
    for name, entry in timings.get("profiles", {}).items():
        for key in ("machine", "conditions", "seconds"):
            if key not in entry:
                raise ValueError(f"{path}: profile {name!r} has no {key!r}")
    return timings


def runtime_sentence(timings: dict, docname: str) -> str:
    """The line at the top of a chapter: its time in the ``book`` and ``ci`` profiles.

    Raises:
        KeyError: when a profile has no figure for the chapter, naming both.
    """
    parts = []
    for profile in PROFILES:
        entry = timings["profiles"].get(profile)
        if entry is None or docname not in entry["seconds"]:
            raise KeyError(f"{TIMINGS_FILE} has no {profile!r} time for {docname!r}")
        parts.append(f"{_seconds(entry['seconds'][docname])} in the `{profile}` profile")
    machines = {timings["profiles"][p]["machine"] for p in PROFILES}
    return (f"*This chapter runs in about {' and '.join(parts)}* ({'; '.join(sorted(machines))}; "
            "every chapter's time is on {doc}`the first page </book/intro>`).")


def _seconds(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s:.0f} s ({s / 60:.1f} min)"


def timings_rows(timings: dict, chapters: list[str], titles: dict[str, str]) -> list[list[str]]:
    """The rows of the timing table: chapter, then seconds per profile (``-`` where not
    measured), then the total."""
    rows, totals = [], {p: 0.0 for p in PROFILES}
    for docname in chapters:
        cells = []
        for profile in PROFILES:
            seconds = timings["profiles"].get(profile, {}).get("seconds", {}).get(docname)
            cells.append("-" if seconds is None else f"{seconds:.0f}")
            totals[profile] += seconds or 0.0
        if any(c != "-" for c in cells):
            rows.append([titles.get(docname) or docname, *cells])
    rows.append(["all chapters", *(f"{totals[p]:.0f}" for p in PROFILES)])
    return rows


def record(build_file, timings_path=TIMINGS_FILE, conditions: str | None = None) -> dict:
    """Merge a build's ``hevbook_timings.json`` into the timings file, replacing the entry of
    the build's profile.

    Args:
        build_file: ``<outdir>/hevbook_timings.json`` of a finished build.
        timings_path: the timings file to update (written atomically).
        conditions: what the machine was doing ("idle", "busy: ..."); default the build's.

    Returns:
        The updated timings.
    """
    with open(build_file) as f:
        build = json.load(f)
    timings = read_timings(timings_path) if os.path.exists(timings_path) else {"profiles": {}}
    entry = {k: build[k] for k in ("machine", "command", "measured", "seconds")}
    entry["conditions"] = conditions or build.get("conditions", "not recorded")
    timings["profiles"][build["profile"]] = entry
    tmp = f"{timings_path}.tmp"
    with open(tmp, "w") as f:
        json.dump(timings, f, indent=1, sort_keys=True)
        f.write("\n")
    os.replace(tmp, timings_path)
    return timings


def machine_description() -> str:
    """The build machine in words: CPU cores and processor."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{cores} CPU cores ({cpu})"


# --- Sphinx ------------------------------------------------------------------------------------

def _directives():
    from docutils import nodes
    from docutils.statemachine import StringList
    from sphinx.util import logging
    from sphinx.util.docutils import SphinxDirective

    logger = logging.getLogger(__name__)

    class _MarkdownDirective(SphinxDirective):
        def parse(self, text: str):
            container = nodes.container()
            self.state.nested_parse(StringList(text.splitlines(), source=self.env.docname),
                                    self.content_offset, container)
            return container.children

        def root(self) -> Path:
            return Path(self.env.srcdir)

        def warn(self, message: str):
            logger.warning(message, location=(self.env.docname, self.lineno))
            return []

        def titles(self, chapters):
            out = {}
            for docname in chapters:
                for suffix in (".ipynb", ".md"):
                    path = self.root() / f"{docname}{suffix}"
                    if path.exists():
                        out[docname] = page_title(path)
                        self.env.note_dependency(str(path))
            return out

    class ChaptersDirective(_MarkdownDirective):
        """The chapter list of ``_toc.yml``, one described line each."""
        has_content = True

        def run(self):
            toc = self.root() / "_toc.yml"
            self.env.note_dependency(str(toc))
            try:
                parts = toc_parts(toc)
                described = parse_chapter_lines(self.content)
            except ValueError as error:
                return self.warn(str(error))
            chapters = [c for _, _, part in parts for c in part]
            for problem in chapter_list_problems(chapters, described):
                self.warn(problem)
            lines = []
            for index, (caption, numbered, part) in enumerate(parts):
                if caption and index > 0:  # the first part sits under the page's own heading
                    lines += [f"**{caption}**", ""]
                for k, c in enumerate(part, 1):
                    mark = f"{k}." if numbered else "-"
                    lines.append(f"{mark} {{doc}}`/{c}`: {described.get(c, '')}".rstrip(": "))
                lines.append("")
            return self.parse("\n".join(lines))

    class FindingsDirective(_MarkdownDirective):
        """The book's verdicts, from the committed summaries."""
        optional_arguments = 1

        def run(self):
            from hevbook.experiments import findings

            results = self.root() / (self.arguments[0] if self.arguments
                                     else "results/experiments/book")
            for name in findings.SUMMARY_FILES.values():
                self.env.note_dependency(str(results / name))
            try:
                summaries = findings.read_summaries(str(results))
            except FileNotFoundError as error:
                return self.warn(str(error))
            return self.parse(findings.findings_markdown(summaries))

    class RuntimeDirective(_MarkdownDirective):
        """How long the current chapter runs, in both profiles."""

        def run(self):
            path = self.root() / TIMINGS_FILE
            self.env.note_dependency(str(path))
            try:
                sentence = runtime_sentence(read_timings(path), self.env.docname)
            except (OSError, KeyError, ValueError) as error:
                return self.warn(str(error).strip("'\""))
            return self.parse(sentence)

    class TimingsDirective(_MarkdownDirective):
        """Every chapter's measured time, in a table, with the machines."""

        def run(self):
            path = self.root() / TIMINGS_FILE
            toc = self.root() / "_toc.yml"
            self.env.note_dependency(str(path))
            self.env.note_dependency(str(toc))
            try:
                timings = read_timings(path)
                chapters = toc_chapters(toc)
            except (OSError, ValueError) as error:
                return self.warn(str(error))
            rows = timings_rows(timings, chapters, self.titles(chapters))
            table = nodes.table(classes=["colwidths-auto"])
            group = nodes.tgroup(cols=1 + len(PROFILES))
            table += group
            for _ in range(1 + len(PROFILES)):
                group += nodes.colspec(colwidth=1)
            head, body = nodes.thead(), nodes.tbody()
            group += head
            group += body
            for target, cells in ((head, ["chapter", *(f"`{p}` profile (s)" for p in PROFILES)]),
                                  *((body, r) for r in rows)):
                row = nodes.row()
                for cell in cells:
                    entry = nodes.entry()
                    entry += self.parse(cell)
                    row += entry
                target += row
            notes = "\n".join(
                f"- `{p}`: {e['machine']}, {e['conditions']}; measured {e.get('measured', '?')}"
                f" by `{e.get('command', '?')}`."
                for p, e in sorted(timings["profiles"].items()))
            return [table, *self.parse(notes)]

    return {"hevbook-chapters": ChaptersDirective, "hevbook-findings": FindingsDirective,
            "hevbook-runtime": RuntimeDirective, "hevbook-timings": TimingsDirective}


def _write_build_timings(app, exception):
    """After a build, each executed notebook's run time into ``<outdir>/hevbook_timings.json``."""
    if exception is not None:
        return
    from myst_nb.sphinx_ import NbMetadataCollector

    seconds = {}
    for docname in sorted(app.env.found_docs):
        data = NbMetadataCollector.get_exec_data(app.env, docname)
        if data and data.get("runtime") is not None and data.get("succeeded"):
            seconds[docname] = round(float(data["runtime"]), 1)
    if not seconds:
        return
    profile = os.environ.get("HEVBOOK_PROFILE", "book")
    prefix = "" if profile == "book" else f"HEVBOOK_PROFILE={profile} "
    build = {"profile": profile, "machine": machine_description(),
             "conditions": "not recorded",
             "command": f"{prefix}jupyter-book build --all -W -n --keep-going .",
             "measured": datetime.date.today().isoformat(), "seconds": seconds}
    path = Path(app.outdir) / "hevbook_timings.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(build, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)


def setup(app):
    for name, directive in _directives().items():
        app.add_directive(name, directive)
    app.connect("build-finished", _write_build_timings)
    return {"parallel_read_safe": True, "parallel_write_safe": True}


def main(argv=None) -> int:
    """``python hevbook_pages.py record BUILD_FILE [--conditions TEXT]``: merge a build's
    timings into :data:`TIMINGS_FILE` (run from the book's root)."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="merge <outdir>/hevbook_timings.json of a build")
    rec.add_argument("build_file")
    rec.add_argument("--timings", default=TIMINGS_FILE)
    rec.add_argument("--conditions", default=None,
                     help='what the machine was doing, e.g. "idle" (default: not recorded)')
    args = parser.parse_args(argv)
    timings = record(args.build_file, args.timings, args.conditions)
    for profile, entry in sorted(timings["profiles"].items()):
        print(f"{profile}: {len(entry['seconds'])} pages, {sum(entry['seconds'].values()):.0f} s"
              f" on {entry['machine']} ({entry['conditions']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
