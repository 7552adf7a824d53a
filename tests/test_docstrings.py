"""Every public function and class of the documented API has a docstring with its arguments.

The API reference pages of the book are generated from these docstrings, so a public callable
without one, or one whose arguments go undocumented, would leave a hole in the reference.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import pathlib
import re

import pytest

import hevbook

def _api_modules() -> list:
    """Every module the API reference (book/api/*.md) documents with ``automodule``."""
    names = []
    for page in sorted(API_PAGES.glob("*.md")):
        names += re.findall(r"^\.\. automodule:: (\S+)", page.read_text(), re.MULTILINE)
    return list(dict.fromkeys(names))


def _package_modules(packages: bool) -> list:
    """The modules of the hevbook package by dotted name: the packages' ``__init__`` modules
    (``packages=True``) or every other module."""
    root = pathlib.Path(hevbook.__file__).parent
    names = []
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root.parent).with_suffix("").parts
        if (parts[-1] == "__init__") == packages:
            names.append(".".join(parts[:-1] if packages else parts))
    return names


API_PAGES = pathlib.Path(__file__).resolve().parent.parent / "book" / "api"
#: the modules whose public API must be documented: those the API reference shows, and the
#: packages, whose names are re-exported from the modules that define them.
MODULES = list(dict.fromkeys(_api_modules() + _package_modules(packages=True)))
#: modules the API reference leaves out on purpose: the ``python -m hevbook`` entry point and
#: the command line, whose one public function is checked through EXTRA and documented with
#: ``autofunction``.
NOT_IN_API = {"hevbook.__main__", "hevbook.cli"}
#: single callables checked outside the modules above.
EXTRA = [("hevbook.cli", "main")]

ATTRIBUTES_SECTION = re.compile(r"^\s*Attributes:\s*$", re.MULTILINE)
ARGS_SECTION = re.compile(r"^\s*(Args|Arguments|Parameters):\s*$", re.MULTILINE)


def _own_public(module):
    """(name, object) of the public functions and classes defined in ``module`` itself."""
    names = getattr(module, "__all__", None) or [n for n in vars(module) if not n.startswith("_")]
    for name in names:
        if name.startswith("_"):
            continue
        obj = getattr(module, name)
        if not (inspect.isfunction(obj) or inspect.isclass(obj)):
            continue
        if not getattr(obj, "__module__", "").startswith("hevbook"):
            continue  # re-exported from another package
        yield name, obj


def _takes_arguments(func) -> bool:
    try:
        params = inspect.signature(func).parameters
    except (TypeError, ValueError):
        return False
    return any(p for p in params if p not in ("self", "cls"))


def _problems(qualname: str, obj, fallback_doc: str | None = None) -> list[str]:
    doc = inspect.getdoc(obj) if not inspect.isclass(obj) else obj.__dict__.get("__doc__")
    if not doc or not doc.strip():
        return [f"{qualname}: no docstring"]
    if inspect.isclass(obj):
        return []
    if _takes_arguments(obj) and not ARGS_SECTION.search(doc) and not (
            fallback_doc and ARGS_SECTION.search(fallback_doc)):
        return [f"{qualname}: takes arguments but its docstring has no Args: section"]
    return []


def _class_problems(qualname: str, cls) -> list[str]:
    problems = _problems(qualname, cls)
    class_doc = cls.__dict__.get("__doc__") or ""
    init = cls.__dict__.get("__init__")
    documented = ARGS_SECTION.search(class_doc) or ARGS_SECTION.search(
        inspect.getdoc(init) or "") or (dataclasses.is_dataclass(cls)  # fields are the arguments
                                         and ATTRIBUTES_SECTION.search(class_doc))
    if init is not None and _takes_arguments(init) and not documented:
        problems.append(f"{qualname}: __init__ takes arguments but neither the class nor "
                        f"__init__ documents them in an Args: section")
    for name, member in vars(cls).items():
        if name.startswith("_"):
            continue  # private and dunder methods
        if isinstance(member, property):
            continue
        if isinstance(member, (staticmethod, classmethod)):
            member = member.__func__
        if not inspect.isfunction(member):
            continue
        # a method overriding a documented base-class method inherits its documentation
        inherited = None
        for base in cls.__mro__[1:]:
            if name in vars(base):
                inherited = inspect.getdoc(getattr(base, name))
                break
        if not (member.__doc__ or "").strip() and inherited:
            if _takes_arguments(member) and not ARGS_SECTION.search(inherited):
                problems.append(f"{qualname}.{name}: takes arguments but the inherited "
                                f"docstring has no Args: section")
            continue
        problems.extend(_problems(f"{qualname}.{name}", member))
    return problems


def _all_problems() -> list[str]:
    problems, seen = [], set()
    for modname in MODULES:
        module = importlib.import_module(modname)
        if not (module.__doc__ or "").strip():
            problems.append(f"{modname}: no module docstring")
        for name, obj in _own_public(module):
            key = (obj.__module__, obj.__qualname__)
            if key in seen:
                continue
            seen.add(key)
            qualname = f"{obj.__module__}.{obj.__qualname__}"
            if inspect.isclass(obj):
                problems.extend(_class_problems(qualname, obj))
            else:
                problems.extend(_problems(qualname, obj))
    for modname, name in EXTRA:
        obj = getattr(importlib.import_module(modname), name)
        problems.extend(_problems(f"{modname}.{name}", obj))
    return problems


def test_every_module_is_in_the_api_reference():
    missing = [m for m in _package_modules(packages=False) if m not in MODULES and m not in NOT_IN_API]
    assert not missing, ("modules that no page of book/api documents (add an automodule "
                         "entry):\n  " + "\n  ".join(missing))


def test_public_api_is_documented():
    problems = _all_problems()
    assert not problems, "undocumented public API:\n  " + "\n  ".join(problems)


@pytest.mark.parametrize("modname", MODULES)
def test_documented_module_imports(modname):
    """The API reference imports every documented module: each must import on its own."""
    importlib.import_module(modname)


def test_the_api_index_lists_every_module_of_each_page():
    """book/api/index.md's table names, for each page, the modules that page documents."""
    index = (API_PAGES / "index.md").read_text()
    problems = []
    for page in sorted(API_PAGES.glob("*.md")):
        if page.name == "index.md":
            continue
        row = re.search(r"^\| \{doc\}`%s` \|([^|]*)\|" % page.stem, index, re.MULTILINE)
        if row is None:
            problems.append(f"{page.name}: no row in index.md")
            continue
        listed = set(re.findall(r"`([\w.]+)`", row.group(1)))
        shown = set(re.findall(r"^\.\. automodule:: (\S+)", page.read_text(), re.MULTILINE))
        if shown - listed:
            problems.append(f"{page.name}: index.md's row leaves out {sorted(shown - listed)}")
    assert not problems, "\n".join(problems)
