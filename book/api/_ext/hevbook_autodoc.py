"""Two fixes to how autodoc and napoleon read the docstrings of data and attributes.

Loaded by ``_config.yml`` (``sphinx: local_extensions``) for the API reference pages; it also
loads ``hevbook_pages``, the directives of the book's pages that read ``_toc.yml`` and ``results/``.

* napoleon reads the first line of a data or attribute docstring (a ``#:`` comment) as
  ``type: description`` whenever it holds a colon, so ``#: turn rate (200 deg/s: 4 deg a step)``
  would become a type named "turn rate (200 deg/s". The docstrings of this package never give a
  type that way (types come from the annotations), so such docstrings are passed to napoleon
  behind an empty comment line, which it takes as the whole "inline attribute" line.
* ``autodata`` of a dict or tuple without a ``#:`` comment shows the docstring of ``dict`` or
  ``tuple`` itself; that inherited text is dropped, so the directive's own content stands alone.
"""

from __future__ import annotations

import inspect

_DATA_LIKE = ("data", "attribute", "property")


def _process_docstring(app, what, name, obj, options, lines):
    if what not in _DATA_LIKE or not lines:
        return
    type_doc = getattr(type(obj), "__doc__", None)
    if what != "property" and isinstance(type_doc, str) and \
            "\n".join(lines).strip() == inspect.cleandoc(type_doc).strip():
        lines[:] = []
        return
    if ":" in lines[0]:
        lines[:0] = ["..", ""]  # an empty comment: napoleon's "inline attribute" line


def setup(app):
    # before napoleon (priority 500), so that it sees the changed lines
    app.connect("autodoc-process-docstring", _process_docstring, priority=400)
    # the book's directives that read _toc.yml and results/ (hevbook_pages.py, beside this one)
    app.setup_extension("hevbook_pages")
    return {"parallel_read_safe": True, "parallel_write_safe": True}
