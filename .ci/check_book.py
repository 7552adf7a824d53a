#!/usr/bin/env python
r"""Open the built HTML book in headless Chromium, as a reader sees it, and check every page.

Usage (after a build)::

    python .ci/check_book.py _build/html [--toc _toc.yml] [--screenshots _build/screenshots]

For every page of the table of contents (the root page also through ``index.html``) the check

* loads the page, waits for MathJax to typeset it, and fails on every SEVERE entry of the
  browser's console log: an error of any script, a resource that failed to load (a CDN
  included: the check runs with no network, as a reader may). The one allowance is
  ``KNOWN_HARMLESS``, for a request the browser makes of its own accord, with the reason;
  every entry ignored is still printed;
* fails on a Markdown table that reached the page as text instead of a table: a line of the
  page's visible text (outside ``<pre>`` and ``<code>``) that is a row ``| ... |`` followed by
  a separator line ``|---|---|`` (which docutils prints as ``|—|—|``, em dashes: so code
  cells that print Markdown showed their tables before that output was parsed as MyST), or
  a separator run ``|---|---|`` within a line;
* fails on TeX source in the page's visible text (outside ``<pre>`` and ``<code>``, after
  MathJax ran): math delimiters ``\(``, ``\)``, ``\[``, ``\]``, ``$$`` or ``$...$`` around
  a formula, or a TeX command such as ``\frac`` or ``\mathbf``, which mean the math was not
  typeset;
* fails on every request the page makes that the book's server answers with an error;
* checks that every ``<img>`` in the main content is loaded and not empty (``naturalWidth > 0``);
* checks that every matplotlib animation (``Animation.to_jshtml``) has more than one frame and
  that every frame decodes to an image;
* checks that every link that points inside the book (relative links, anchors, the navigation)
  leads to an existing file and, for ``#anchor``, to an existing id on that page;
* saves a full-page screenshot to ``<screenshots>/<page>.png`` (default: ``screenshots`` beside
  the HTML folder, i.e. ``_build/screenshots``).

It prints a table (page, load time, figures, animations and their frames, links checked,
screenshot) and exits 1 listing every failure.

The pages are served over HTTP from a local server on 127.0.0.1 (a thread of this process),
not opened as file:// URLs: Chromium gives every file:// page an opaque origin, so scripts that
fetch other files of the book (the search index, the theme's scripts) fail or behave unlike
they do for a reader of the published book, and file:// has no notion of a missing resource
that can be told apart from a blocked one. Over HTTP every missing file is a 404 this check sees.

Chromium and chromedriver come from the Debian packages ``chromium`` and ``chromium-driver``
(/usr/bin/chromium, /usr/bin/chromedriver); Selenium Manager is kept offline (SE_OFFLINE).
"""

from __future__ import annotations

import argparse
import functools
import http.server
import os
import re
import sys
import tempfile
import threading
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

import yaml

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
WINDOW_WIDTH = 1280
WINDOW_HEIGHT = 900
PAGE_TIMEOUT_S = 30.0
# A full-page screenshot of a tall page (chapter 6 is about 87,000 px) renders for a minute or
# more on a busy 2-core machine; it gets its own limit, not the page load's.
SCREENSHOT_TIMEOUT_S = 300.0

# Console messages that are known to be harmless: (name, regular expression matched against
# the console entry's message, the reason it does not mean a broken book). Every entry ignored
# this way is still printed, grouped by name.
KNOWN_HARMLESS: list[tuple[str, str, str]] = [
    (
        "favicon",
        r"/favicon\.ico - Failed to load resource: the server responded with a status of 404",
        "Chromium asks for /favicon.ico on its own for index.html, the redirect page that "
        "jupyter-book writes without an icon; no page of the book links to it, so the cause is "
        "the browser's, not the book's.",
    ),
]

# Requests the book's server answers with an error that are known to be harmless, with the
# reason (matched against the request's path). Every one ignored this way is still printed.
KNOWN_HARMLESS_REQUESTS: list[tuple[str, str, str]] = [
    ("favicon", r"^/favicon\.ico$", "Chromium's own request for a site icon (see KNOWN_HARMLESS)."),
]

# Flags for headless Chromium on a machine with no network: without the background-networking
# flags Chromium tries to reach Google's services at start-up.
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--hide-scrollbars",
    f"--window-size={WINDOW_WIDTH},{WINDOW_HEIGHT}",
]


@dataclass
class PageResult:
    page: str  # the name shown in the table
    url_path: str  # path of the page inside the HTML folder
    load_ms: float = 0.0
    figures: int = 0
    animations: list[int] = field(default_factory=list)  # frames per animation
    links_checked: int = 0
    external_links: int = 0
    tables: int = 0  # <table> elements in the main content
    screenshot: str = ""
    failures: list[str] = field(default_factory=list)
    ignored: list[tuple[str, str]] = field(default_factory=list)  # (known-harmless name, entry)


# ---------------------------------------------------------------------------------------------
# Table of contents


def toc_pages(toc_path: Path) -> list[str]:
    """The documents of a jupyter-book ``_toc.yml`` (root first), in reading order."""
    toc = yaml.safe_load(toc_path.read_text())
    pages: list[str] = []

    def walk(entries):
        for entry in entries or []:
            if not isinstance(entry, dict):
                continue
            if "file" in entry:
                pages.append(str(entry["file"]))
            if "glob" in entry:
                raise ValueError(f"{toc_path}: glob entries are not supported: {entry['glob']!r}")
            for key in ("parts", "chapters", "sections"):
                walk(entry.get(key))

    pages.append(str(toc["root"]))
    walk([toc])
    return pages


def page_html_path(docname: str) -> str:
    """``book/intro`` (or ``book/intro.md``/``.ipynb``) -> ``book/intro.html``."""
    stem = re.sub(r"\.(md|ipynb|rst)$", "", docname)
    return stem + ".html"


# ---------------------------------------------------------------------------------------------
# The local web server


class _Handler(http.server.SimpleHTTPRequestHandler):
    errors: list[tuple[int, str]]  # set per server

    def log_message(self, format, *args):  # noqa: A002 - quiet
        pass

    def send_response(self, code, message=None):
        if code >= 400:
            self.server.errors.append((code, self.path))  # type: ignore[attr-defined]
        super().send_response(code, message)


def start_server(html_dir: Path) -> tuple[http.server.ThreadingHTTPServer, str]:
    handler = functools.partial(_Handler, directory=str(html_dir))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    server.errors = []  # type: ignore[attr-defined]
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, name="book-server", daemon=True)
    thread.start()
    host, port = server.server_address[:2]
    return server, f"http://{host}:{port}"


# ---------------------------------------------------------------------------------------------
# The browser


def start_browser(user_data_dir: str):
    os.environ.setdefault("SE_OFFLINE", "true")  # Selenium Manager must not download anything
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in CHROMIUM_ARGS:
        options.add_argument(arg)
    options.add_argument(f"--user-data-dir={user_data_dir}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    service = Service(executable_path=CHROMEDRIVER)
    driver = webdriver.Chrome(service=service, options=options)
    driver.set_page_load_timeout(PAGE_TIMEOUT_S)
    return driver


# The page is ready when it has loaded, every <img> has finished (loaded or failed) and every
# matplotlib animation object exists with all its frames finished.
JS_READY = """
if (document.readyState !== 'complete') return false;
// MathJax 3 typesets after the page has loaded: wait for its first typesetting to finish
// (where the MathJax script did not load, there is nothing to wait for).
const mj = window.MathJax;
if (mj && mj.startup && mj.startup.promise) {
  if (!window.__checkBookMathHooked) {
    window.__checkBookMathHooked = true;
    const done = () => { window.__checkBookMathDone = true; };
    mj.startup.promise.then(done, done);
  }
  if (!window.__checkBookMathDone) return false;
}
for (const img of document.images) { if (!img.complete) return false; }
for (const img of document.querySelectorAll('img[id^="_anim_img"]')) {
  const anim = window['anim' + img.id.slice('_anim_img'.length)];
  if (!anim || !anim.frames) return false;
  for (const f of anim.frames) { if (!f.complete) return false; }
}
return true;
"""

JS_INSPECT = """
const main = document.querySelector('main#main-content') || document.querySelector('main')
  || document.body;
const nav = performance.getEntriesByType('navigation')[0];
const imgs = Array.from(main.querySelectorAll('img')).map(img => ({
  src: (img.getAttribute('src') || '').slice(0, 120),
  anim: img.id.startsWith('_anim_img'),
  complete: img.complete,
  width: img.naturalWidth,
  height: img.naturalHeight,
}));
const anims = Array.from(document.querySelectorAll('img[id^="_anim_img"]')).map(img => {
  const id = img.id.slice('_anim_img'.length);
  const anim = window['anim' + id];
  const slider = document.getElementById('_anim_slider' + id);
  return {
    id: id,
    exists: !!(anim && anim.frames),
    frames: anim && anim.frames ? anim.frames.length : 0,
    decoded: anim && anim.frames ? anim.frames.filter(f => f.naturalWidth > 0).length : 0,
    slider_max: slider ? Number(slider.max) : -1,
  };
});
// The text a reader sees as prose: the main content without code, scripts and typeset math.
const prose = main.cloneNode(true);
for (const el of prose.querySelectorAll(
    'pre, code, kbd, samp, script, style, template, noscript, textarea, svg, mjx-container')) {
  el.remove();
}
const links = Array.from(document.querySelectorAll('a[href]')).map(a => ({
  raw: a.getAttribute('href'),
  abs: a.href,
}));
return {
  url: location.href,
  load_ms: nav ? nav.loadEventEnd - nav.startTime : -1,
  imgs: imgs,
  anims: anims,
  links: links,
  prose: prose.textContent,
  tables: main.querySelectorAll('table').length,
};
"""

JS_HAS_ANCHOR = """
const name = arguments[0];
return !!(document.getElementById(name) || document.getElementsByName(name).length);
"""


# ---------------------------------------------------------------------------------------------
# The page's visible text: Markdown tables and TeX that did not become a table or typeset math

#: a Markdown table row: a line that starts and ends with a pipe
_TABLE_ROW = re.compile(r"^\s*\|.*\|\s*$")
#: one cell of a Markdown table's separator line: ---, :---:, ---: or, as docutils' smart
#: quotes print "---" in a paragraph, an em dash
_SEPARATOR_CELL = r"\s*:?(?:-{3,}|[\u2013\u2014][\u2013\u2014-]*):?\s*"
#: a Markdown table's separator line: | --- | :---: | ---: |
_TABLE_SEPARATOR = re.compile(rf"^\s*\|?({_SEPARATOR_CELL}\|)+({_SEPARATOR_CELL})?$")
#: two or more separator cells within one line of text (a table flowed into a paragraph)
_TABLE_SEPARATOR_RUN = re.compile(rf"(\|{_SEPARATOR_CELL}){{2,}}\|")
#: TeX that MathJax would have replaced: delimiters, display dollars, $...$ around a formula
#: (no space just inside either dollar, so "$5 and $6" is not one), and the commands the
#: book's mathematics uses most
_TEX_SOURCE = re.compile(
    r"\\[()\[\]]|\$\$"
    r"|(?<![\\$\w])\$(?=\S)[^$\n]{1,200}(?<=[^\s\\])\$(?![\w$])"
    r"|\\(?:frac|dfrac|tfrac|mathbf|mathrm|mathcal|mathbb|mathit|boldsymbol|operatorname|text"
    r"|sum|prod|int|sqrt|left|right|begin|end|cdot|cdots|ldots|times|alpha|beta|gamma|delta"
    r"|epsilon|varepsilon|lambda|theta|sigma|mu|pi|tau|omega|hat|tilde|bar|vec|leq|geq|le|ge"
    r"|neq|approx|infty|partial|nabla|log|exp|min|max|arg|in|mid)(?![A-Za-z])")


def _snippet(text: str, start: int, end: int, width: int = 40) -> str:
    a, b = max(0, start - width), min(len(text), end + width)
    return " ".join(text[a:b].split())


def raw_markdown_tables(prose: str) -> list[str]:
    """The Markdown tables that reached the page as text: the header row of each (shortened).

    Args:
        prose: the page's visible text outside code (newlines as in the HTML source).
    """
    found: list[str] = []
    lines = prose.splitlines()
    for i, line in enumerate(lines):
        nxt = lines[i + 1] if i + 1 < len(lines) else ""
        if _TABLE_ROW.match(line) and _TABLE_SEPARATOR.match(nxt):
            found.append(" ".join(line.split())[:100])  # the header row of a table
        elif (match := _TABLE_SEPARATOR_RUN.search(line)) is not None \
                and not (i > 0 and _TABLE_ROW.match(lines[i - 1]) and _TABLE_SEPARATOR.match(line)):
            found.append(_snippet(line, match.start(), match.end()))  # a table in one line
    return list(dict.fromkeys(found))


def raw_tex(prose: str) -> list[str]:
    """TeX source in the page's visible text: each hit with some text around it.

    Args:
        prose: the page's visible text outside code, after MathJax ran.
    """
    return list(dict.fromkeys(f"{m.group(0)} in ...{_snippet(prose, m.start(), m.end(), 25)}..."
                              for m in _TEX_SOURCE.finditer(prose)))


def _console(driver) -> list[dict]:
    return driver.get_log("browser")


def _classify_console(entries: list[dict], result: PageResult) -> None:
    for entry in entries:
        if entry.get("level") != "SEVERE":
            continue
        message = entry.get("message", "")
        name = next((name for name, pattern, _ in KNOWN_HARMLESS if re.search(pattern, message)),
                    None)
        if name is None:
            result.failures.append(f"console SEVERE: {message}")
        else:
            result.ignored.append((name, f"console SEVERE: {message}"))


# ---------------------------------------------------------------------------------------------
# Links


class _AnchorIndex:
    """The ids (and <a name>s) of the book's HTML files, read from the files once each."""

    def __init__(self):
        self._cache: dict[Path, set[str]] = {}

    def ids(self, path: Path) -> set[str]:
        if path not in self._cache:
            from bs4 import BeautifulSoup

            soup = BeautifulSoup(path.read_text(encoding="utf-8", errors="replace"), "html.parser")
            found = {tag["id"] for tag in soup.find_all(id=True)}
            found |= {tag["name"] for tag in soup.find_all("a", attrs={"name": True})}
            self._cache[path] = found
        return self._cache[path]


def _check_links(driver, links, origin, html_dir, page_file, result, anchors) -> None:
    seen: set[str] = set()
    root = html_dir.resolve()
    for link in links:
        raw, absolute = link["raw"], link["abs"]
        parsed = urllib.parse.urlsplit(absolute)
        if parsed.scheme not in ("http", "https"):
            continue  # mailto:, javascript:, data: - nothing to resolve in the book
        if f"{parsed.scheme}://{parsed.netloc}" != origin:
            result.external_links += 1  # outside the book; the check runs without a network
            continue
        key = parsed.path + "#" + parsed.fragment
        if key in seen:
            continue
        seen.add(key)
        result.links_checked += 1
        target = (root / urllib.parse.unquote(parsed.path).lstrip("/")).resolve()
        if target != root and root not in target.parents:
            result.failures.append(f"link {raw!r} points outside the book")
            continue
        if target.is_dir():
            target = target / "index.html"
        if not target.is_file():
            result.failures.append(f"link {raw!r}: no such file {target.relative_to(root)}")
            continue
        fragment = urllib.parse.unquote(parsed.fragment)
        if not fragment or target.suffix != ".html":
            continue
        if target == page_file:
            ok = driver.execute_script(JS_HAS_ANCHOR, fragment)
        else:
            ok = fragment in anchors.ids(target)
        if not ok:
            where = "this page" if target == page_file else str(target.relative_to(root))
            result.failures.append(f"link {raw!r}: no id {fragment!r} on {where}")


# ---------------------------------------------------------------------------------------------
# One page


def _full_page_screenshot(driver, path: Path) -> None:
    from selenium.common.exceptions import WebDriverException

    height = driver.execute_script(
        "return Math.max(document.documentElement.scrollHeight, document.body.scrollHeight);"
    )
    driver.set_page_load_timeout(SCREENSHOT_TIMEOUT_S)  # the renderer's limit while it captures
    try:
        driver.set_window_size(WINDOW_WIDTH, int(height))
        # The window may be taller than its viewport (browser frame): grow it by the difference.
        inner = driver.execute_script("return window.innerHeight;")
        if inner < height:
            driver.set_window_size(WINDOW_WIDTH, int(height + (height - inner)))
        time.sleep(0.2)  # let the layout settle at the new size
        path.parent.mkdir(parents=True, exist_ok=True)
        if not driver.save_screenshot(str(path)):
            raise WebDriverException("save_screenshot returned False")
    finally:
        driver.set_page_load_timeout(PAGE_TIMEOUT_S)
        driver.set_window_size(WINDOW_WIDTH, WINDOW_HEIGHT)


def check_page(driver, server, origin, html_dir, url_path, name, screenshot_path, anchors,
               expect_path=None) -> PageResult:
    from selenium.common.exceptions import TimeoutException, WebDriverException
    from selenium.webdriver.support.ui import WebDriverWait

    result = PageResult(page=name, url_path=url_path)
    _console(driver)  # drop what earlier pages left in the log
    server.errors.clear()
    started = time.perf_counter()
    try:
        driver.get(f"{origin}/{url_path}")
        if expect_path is not None:  # a redirecting page: wait for the page it leads to
            WebDriverWait(driver, PAGE_TIMEOUT_S).until(
                lambda d: urllib.parse.urlsplit(d.current_url).path == "/" + expect_path
            )
        WebDriverWait(driver, PAGE_TIMEOUT_S, poll_frequency=0.05).until(
            lambda d: d.execute_script(JS_READY)
        )
    except TimeoutException:
        result.failures.append(
            f"not ready after {PAGE_TIMEOUT_S:.0f} s (still loading images or animations, or "
            f"no redirect to {expect_path}); at {driver.current_url}"
        )
    except WebDriverException as error:
        result.failures.append(f"could not load: {error.msg}")
        return result
    wall_ms = (time.perf_counter() - started) * 1000.0

    info = driver.execute_script(JS_INSPECT)
    result.load_ms = info["load_ms"] if info["load_ms"] > 0 else wall_ms
    current = urllib.parse.unquote(urllib.parse.urlsplit(info["url"]).path).lstrip("/")
    page_file = (html_dir / current).resolve()

    for img in info["imgs"]:
        if not img["anim"]:
            result.figures += 1
        if not img["complete"] or img["width"] <= 0 or img["height"] <= 0:
            result.failures.append(
                f"image not shown (naturalWidth {img['width']}, naturalHeight {img['height']}): "
                f"{img['src'] or '(no src)'}"
            )
    for anim in info["anims"]:
        result.animations.append(anim["frames"])
        if not anim["exists"]:
            result.failures.append(f"animation {anim['id']}: its Animation object was not created")
        elif anim["frames"] <= 1:
            result.failures.append(f"animation {anim['id']}: {anim['frames']} frame(s)")
        elif anim["decoded"] != anim["frames"]:
            result.failures.append(
                f"animation {anim['id']}: only {anim['decoded']} of {anim['frames']} frames "
                f"decode to an image"
            )
        elif anim["slider_max"] != anim["frames"] - 1:
            result.failures.append(
                f"animation {anim['id']}: slider goes to {anim['slider_max']}, "
                f"frames {anim['frames']}"
            )

    for row in raw_markdown_tables(info["prose"]):
        result.failures.append(f"a Markdown table shown as text, not as a table: {row!r}")
    hits = raw_tex(info["prose"])
    for hit in hits[:5]:
        result.failures.append(f"TeX source shown as text (math not typeset): {hit}")
    if len(hits) > 5:
        result.failures.append(f"... and {len(hits) - 5} more pieces of TeX source shown as text")
    result.tables = info["tables"]

    _check_links(driver, info["links"], origin, html_dir, page_file, result, anchors)

    if screenshot_path is not None:
        try:
            _full_page_screenshot(driver, screenshot_path)
            result.screenshot = str(screenshot_path)
        except WebDriverException as error:
            result.failures.append(f"screenshot failed: {error.msg}")

    _classify_console(_console(driver), result)
    for code, path in list(server.errors):
        message = f"the page requested {path}, which the book answers with {code}"
        name = next((name for name, pattern, _ in KNOWN_HARMLESS_REQUESTS
                     if re.search(pattern, path)), None)
        if name is None:
            result.failures.append(message)
        else:
            result.ignored.append((name, message))
    return result


# ---------------------------------------------------------------------------------------------
# The whole book


def check_book(html_dir, toc_path, screenshot_dir=None) -> list[PageResult]:
    """Check every page of the book built in ``html_dir``; one result per page, in order.

    The root page is checked twice: through ``index.html`` (which must lead to it) and as
    itself. Screenshots go to ``screenshot_dir/<page>.png``; None: no screenshots.
    """
    html_dir = Path(html_dir)
    toc_path = Path(toc_path)
    docs = toc_pages(toc_path)
    server, origin = start_server(html_dir)
    anchors = _AnchorIndex()
    results: list[PageResult] = []
    try:
        with tempfile.TemporaryDirectory(prefix="check-book-chromium-") as profile:
            driver = start_browser(profile)
            try:
                root_html = page_html_path(docs[0])
                plan = [("index.html", "index.html", None, root_html)]
                for doc in docs:
                    html = page_html_path(doc)
                    shot = None
                    if screenshot_dir is not None:
                        shot = Path(screenshot_dir) / (html[: -len(".html")] + ".png")
                    plan.append((doc, html, shot, None))
                for name, html, shot, expect in plan:
                    if not (html_dir / html).is_file():
                        missing = PageResult(page=name, url_path=html)
                        missing.failures.append(f"{html} was not built")
                        results.append(missing)
                        continue
                    results.append(
                        check_page(driver, server, origin, html_dir, html, name, shot, anchors,
                                   expect_path=expect)
                    )
            finally:
                driver.quit()
    finally:
        server.shutdown()
        server.server_close()
    return results


def format_table(results: list[PageResult]) -> str:
    header = ("page", "load (ms)", "figures", "tables", "animations (frames)", "links checked",
              "screenshot")
    rows = [header]
    for r in results:
        frames = ", ".join(map(str, r.animations))
        anims = f"{len(r.animations)} ({frames})" if r.animations else "0"
        rows.append((r.page, f"{r.load_ms:.0f}", str(r.figures), str(r.tables), anims,
                     str(r.links_checked), r.screenshot or "-"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def main(argv=None) -> int:
    repo = Path(__file__).resolve().parents[1]
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("html_dir", type=Path, help="the built book, e.g. _build/html")
    parser.add_argument("--toc", type=Path, default=repo / "_toc.yml", help="default: %(default)s")
    parser.add_argument("--screenshots", type=Path, default=None,
                        help="where to save the screenshots "
                        "(default: screenshots/ beside HTML_DIR)")
    args = parser.parse_args(argv)
    for tool in (CHROMIUM, CHROMEDRIVER):
        if not Path(tool).exists():
            print(f"ERROR: {tool} is missing (apt-get install chromium chromium-driver)",
                  file=sys.stderr)
            return 1
    if not (args.html_dir / "index.html").is_file():
        print(f"ERROR: {args.html_dir}/index.html does not exist; build the book first",
              file=sys.stderr)
        return 1
    screenshots = args.screenshots or args.html_dir.resolve().parent / "screenshots"
    started = time.perf_counter()
    results = check_book(args.html_dir, args.toc, screenshots)
    print(format_table(results))
    external = sum(r.external_links for r in results)
    print(f"\n{len(results)} pages in {time.perf_counter() - started:.1f} s; "
          f"{external} links to outside the book not followed (no network).")
    ignored = [(name, r.page, msg) for r in results for name, msg in r.ignored]
    if ignored:
        print(f"\nIgnored as known harmless ({len(ignored)} entries):")
        reasons = {name: why for name, _, why in KNOWN_HARMLESS_REQUESTS + KNOWN_HARMLESS}
        for name in dict.fromkeys(name for name, _, _ in ignored):
            entries = [(page, msg) for n, page, msg in ignored if n == name]
            pages = ", ".join(dict.fromkeys(page for page, _ in entries))
            print(f"  [{name}] {len(entries)} x on {pages}: {reasons[name]}")
            for msg in dict.fromkeys(msg for _, msg in entries):
                print(f"      {msg}")
    failures = [(r.page, msg) for r in results for msg in r.failures]
    if failures:
        print(f"\nFAILED ({len(failures)}):", file=sys.stderr)
        for page, msg in failures:
            print(f"  {page}: {msg}", file=sys.stderr)
        return 1
    print("\nThe book reads as it should in Chromium.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
