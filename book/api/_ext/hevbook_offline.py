"""Pages that load nothing from outside the book: no thebe scripts, no Font Awesome CDN.

Loaded by ``_config.yml`` (``sphinx: local_extensions``). The book is static and is read with
no network (``_build/html/index.html`` opened on the reader's machine), so a page must neither
break on nor depend on anything it cannot fetch. MathJax is served from the book itself by
sphinx-mathjax-offline (``mathjax_path`` in ``_config.yml``); this extension does the rest.

**Thebe, while it is off.** jupyter-book always loads the sphinx-thebe extension, whether or not
``launch_buttons.thebe`` is on. sphinx-thebe (0.3.1) adds, on ``env-before-read-docs``, an
inline script that declares ``const THEBE_JS_URL`` and three more constants, and
``sphinx-thebe.js``. Sphinx 7.4 then writes that inline script twice into every page's
``<head>``: ``app.add_js_file(None, body=...)`` gives the builder a script whose filename is
``None``, and the builder adds the registry's copy again before writing, as filename ``''``,
which does not compare equal. The second copy cannot redeclare the constants, so every page
logged ``Uncaught SyntaxError: Identifier 'THEBE_JS_URL' has already been declared``. With thebe
off nothing on a page uses those scripts (no Binder, no live kernel), so sphinx-thebe's two
per-build handlers (the scripts, and the ``<script type="text/x-thebe-config">`` block it
appends to every page) are disconnected before the sources are read. With
``launch_buttons.thebe: true`` sphinx-thebe is left alone.

**The animation widget's stylesheet.** matplotlib's ``Animation.to_jshtml`` writes a ``<link>``
to Font Awesome 4.4 on a CDN for the icons of its buttons (``<i class="fa fa-play">`` ...).
Offline that request fails (a console error on every page with an animation). The book's theme
(pydata-sphinx-theme) already ships Font Awesome 6 as ``fontawesome.js``, which draws every
``<i class="fa fa-...">`` of the page, these old icon names included (they are aliases in
Font Awesome 6), so the link is dropped from the cell outputs and the buttons keep their icons.
"""

from __future__ import annotations

import re

from docutils import nodes
from sphinx.util import logging

logger = logging.getLogger(__name__)

#: sphinx-thebe's handlers that put thebe's scripts into the pages.
_THEBE_HANDLERS = ("init_thebe_core", "update_thebe_context")
#: the stylesheet link that ``Animation.to_jshtml`` writes (matplotlib 3.x).
_FONT_AWESOME_CDN = re.compile(
    r'<link\b[^>]*href="https://maxcdn\.bootstrapcdn\.com/font-awesome/[^"]*"[^>]*>\s*')


def _thebe_on(app) -> bool:
    options = app.config.html_theme_options or {}
    return bool((options.get("launch_buttons") or {}).get("thebe"))


def _disconnect_thebe(app) -> None:
    if _thebe_on(app):
        return
    removed = []
    for listeners in app.events.listeners.values():
        for listener in list(listeners):
            handler = listener.handler
            if getattr(handler, "__module__", "") == "sphinx_thebe" \
                    and handler.__name__ in _THEBE_HANDLERS:
                app.disconnect(listener.id)
                removed.append(handler.__name__)
    logger.verbose("[hevbook_offline] thebe is off: disconnected %s", ", ".join(removed))


def _drop_font_awesome_cdn(app, doctree, docname) -> None:
    for raw in doctree.findall(nodes.raw):
        if "html" not in raw.get("format", "").split():
            continue
        text = raw.astext()
        if _FONT_AWESOME_CDN.search(text) is None:
            continue
        new = nodes.raw(raw.rawsource, _FONT_AWESOME_CDN.sub("", text), **raw.attributes)
        raw.replace_self(new)


def setup(app):
    app.connect("builder-inited", _disconnect_thebe)
    app.connect("doctree-resolved", _drop_font_awesome_cdn)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
