"""The browser check of the built book (.ci/check_book.py), in headless Chromium.

* ``test_check_finds_what_a_reader_would`` runs the check on a tiny hand-written book (two
  pages, a figure, a matplotlib animation, links and anchors), once intact and once broken,
  so it shows both that a good book passes and that every kind of fault is reported.
* ``test_built_book_reads_in_a_browser`` runs the check on the real build in ``_build/html``.
  The README runs ``pytest tests`` before it builds the book, so there it skips; ``.ci/run``
  runs the script itself after the build.

Both skip when /usr/bin/chromium or /usr/bin/chromedriver is missing
(``apt-get install chromium chromium-driver``) or selenium is not installed.
"""

from __future__ import annotations

import base64
import importlib.util
import io
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / ".ci" / "check_book.py"
BUILT = ROOT / "_build" / "html"


def _load_check():
    spec = importlib.util.spec_from_file_location("check_book", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


check_book = _load_check()

_missing = [
    tool for tool in (check_book.CHROMIUM, check_book.CHROMEDRIVER) if not Path(tool).exists()
]
needs_browser = pytest.mark.skipif(
    bool(_missing),
    reason=f"{' and '.join(_missing)} missing (apt-get install chromium chromium-driver)",
)
pytest.importorskip("selenium", reason="selenium is not installed (pip install -r "
                    "requirements.txt)")


def _png(width: int, height: int) -> str:
    from PIL import Image

    buffer = io.BytesIO()
    Image.new("RGB", (width, height), (200, 40, 40)).save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode()


def _animation_html(frames: int) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation

    fig, ax = plt.subplots(figsize=(1, 1), dpi=30)
    (line,) = ax.plot([0, 1], [0, 0])
    anim = FuncAnimation(fig, lambda i: line.set_ydata([0, i]) or (line,), frames=frames)
    # as the book's build does (book/api/_ext/hevbook_offline.py): no Font Awesome CDN link,
    # which a reader without a network could not load
    html = re.sub(r'<link\b[^>]*href="https://maxcdn\.bootstrapcdn\.com/[^"]*"[^>]*>', "",
                  anim.to_jshtml())
    plt.close(fig)
    return html


PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{title}</title></head>
<body><main id="main-content">
<h1 id="top">{title}</h1>
{body}
</main></body></html>
"""


def _tiny_book(root: Path, broken: bool) -> tuple[Path, Path]:
    html = root / "html"
    (html / "book").mkdir(parents=True)
    (html / "_images").mkdir()
    (html / "_images" / "figure.png").write_bytes(base64.b64decode(_png(40, 30)))
    (html / "index.html").write_text(
        '<meta http-equiv="Refresh" content="0; url=book/intro.html" />\n'
    )
    intro = [
        '<img src="../_images/figure.png" alt="a figure">',
        '<p><a href="chapter.html#results">Results</a>, <a href="#top">top</a>, '
        '<a href="https://example.org/">outside</a>, <a href="mailto:a@b.c">mail</a></p>',
    ]
    chapter = ['<h2 id="results">Results</h2>', _animation_html(3),
               '<p><a href="intro.html">back</a></p>',
               # a rendered table, and table and TeX text inside code, which are allowed
               "<table><tr><th>frame</th><th>IoU</th></tr><tr><td>world</td><td>0.9</td></tr>"
               "</table>",
               "<pre>| frame | IoU |\n|---|---|\n| world | 0.9 |</pre>",
               "<p>The loss is <code>\\frac{a}{b}</code>; it costs $5 or $6.</p>"]
    if broken:
        intro += [
            '<img src="../_images/missing.png" alt="gone">',
            '<p><a href="chapter.html#no-such-section">dangling</a> '
            '<a href="nowhere.html">nowhere</a> <a href="#no-such-id">anchor</a></p>',
            "<script>console.error('something broke');</script>",
            # the same inline script twice (as sphinx-thebe's under Sphinx 7.4)
            "<script>const THEBE_JS_URL = 'x'</script><script>const THEBE_JS_URL = 'x'</script>",
            # a stylesheet from a CDN, which a reader without a network cannot load
            '<link rel="stylesheet" href="https://cdn.invalid/font-awesome.min.css">',
        ]
        chapter += [
            _animation_html(1),
            # Markdown printed by a code cell and parsed as CommonMark, which has no tables
            # (docutils' smart quotes turn its "---" into em dashes)
            "<p>| dataset | world | ego |\n|\u2014|\u2014|\u2014|\n| push_block | 0.9 | 0.6 |</p>",
            "<p>| frame | IoU | |---|---| | world | 0.9 |</p>",  # the same, flowed into one line
            # mathematics that MathJax did not typeset
            '<p>The rotation <span class="math notranslate nohighlight">\\(\\mathbf{R}_k\\)'
            "</span> is known.</p>",
        ]
    (html / "book" / "intro.html").write_text(PAGE.format(title="Intro", body="\n".join(intro)))
    (html / "book" / "chapter.html").write_text(
        PAGE.format(title="Chapter", body="\n".join(chapter))
    )
    toc = root / "_toc.yml"
    toc.write_text("format: jb-book\nroot: book/intro\nchapters:\n  - file: book/chapter\n")
    return html, toc


@needs_browser
def test_check_finds_what_a_reader_would(tmp_path):
    html, toc = _tiny_book(tmp_path / "good", broken=False)
    results = check_book.check_book(html, toc, tmp_path / "shots")
    by_page = {r.page: r for r in results}
    assert list(by_page) == ["index.html", "book/intro", "book/chapter"]
    assert [f for r in results for f in r.failures] == []
    assert by_page["book/intro"].figures == 1
    assert by_page["book/chapter"].tables == 1
    assert by_page["book/chapter"].animations == [3]
    assert by_page["book/intro"].links_checked == 2
    assert by_page["book/intro"].external_links == 1
    shot = tmp_path / "shots" / "book" / "chapter.png"
    assert by_page["book/chapter"].screenshot == str(shot) and shot.stat().st_size > 0

    html, toc = _tiny_book(tmp_path / "bad", broken=True)
    results = check_book.check_book(html, toc, None)
    failures = "\n".join(f for r in results if r.page != "index.html" for f in r.failures)
    assert "image not shown" in failures and "missing.png" in failures
    assert "no id 'no-such-section' on book/chapter.html" in failures
    assert "no such file book/nowhere.html" in failures
    assert "no id 'no-such-id' on this page" in failures
    assert "console SEVERE" in failures and "something broke" in failures
    assert "1 frame(s)" in failures
    assert "Identifier 'THEBE_JS_URL' has already been declared" in failures
    assert "https://cdn.invalid/font-awesome.min.css" in failures
    assert "a Markdown table shown as text, not as a table: '| dataset | world | ego |'" \
        in failures
    assert "TeX source shown as text (math not typeset): \\mathbf in" in failures
    assert "a Markdown table shown as text, not as a table: '| frame | IoU | |---|---|" \
        in failures
    # the table inside <pre> and the TeX inside <code> of the intact page are not reported
    assert failures.count("Markdown table shown as text") == 2
    assert "/_images/missing.png, which the book answers with 404" in failures


BUILD_COMMAND = "HEVBOOK_PROFILE=ci jupyter-book build --all -W -n --keep-going ."


@needs_browser
def test_built_book_reads_in_a_browser(tmp_path):
    index = BUILT / "index.html"
    if not index.is_file():
        pytest.skip(f"no built book: {index} does not exist (build it with `{BUILD_COMMAND}`; "
                    ".ci/run checks the book in a browser after its build)")
    if index.stat().st_mtime < (ROOT / "_toc.yml").stat().st_mtime:
        pytest.skip(f"the built book in {BUILT} is older than _toc.yml; rebuild it with "
                    f"`{BUILD_COMMAND}`")
    results = check_book.check_book(BUILT, ROOT / "_toc.yml", tmp_path / "screenshots")
    print(check_book.format_table(results))
    failures = [f"{r.page}: {f}" for r in results for f in r.failures]
    assert not failures, "\n".join(failures)
    assert all(r.screenshot for r in results if r.page != "index.html")
