"""One version, written once in ``hevbook/__init__.py``: the package metadata, the command,
the changelog's latest entry and the book's title page all say the same."""

import importlib.metadata
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import yaml

import hevbook

ROOT = Path(__file__).resolve().parents[1]


def test_version_is_a_release_number():
    assert re.fullmatch(r"\d+\.\d+\.\d+", hevbook.__version__), hevbook.__version__


def test_pyproject_reads_the_version_from_the_package_without_importing_it():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "hevbook.__version__"}
    # setuptools reads the literal statically: no hevbook (and so no torch) is imported
    code = ("import sys; from setuptools.config.expand import read_attr; "
            "print(read_attr('hevbook.__version__', {}, '.')); "
            "print(sorted(m for m in ('hevbook', 'torch', 'numpy', 'pymunk') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True, timeout=60).stdout.split("\n")
    assert out[0] == hevbook.__version__ and out[1] == "[]", out


def test_installed_metadata_matches():
    assert importlib.metadata.version("hevbook") == hevbook.__version__, \
        "the installed metadata is stale: run pip install --no-deps -e ."


def test_changelog_latest_entry_is_this_version():
    text = (ROOT / "CHANGELOG.md").read_text()
    releases = re.findall(r"^## \[(\d+\.\d+\.\d+)\] - (\d{4}-\d{2}-\d{2})$", text, re.MULTILINE)
    assert releases, "CHANGELOG.md has no '## [X.Y.Z] - YYYY-MM-DD' entry"
    assert releases[0][0] == hevbook.__version__
    headings = re.findall(r"^## \[([^\]]+)\]", text, re.MULTILINE)
    assert headings[0] in ("Unreleased", hevbook.__version__), headings


def test_book_title_page_shows_this_version():
    config = yaml.safe_load((ROOT / "_config.yml").read_text())
    parse = config.get("parse", {})
    assert "substitution" in parse.get("myst_enable_extensions", [])
    substitutions = parse.get("myst_substitutions") or {}
    assert substitutions.get("version") == hevbook.__version__, (
        f"_config.yml needs parse: myst_substitutions: version: \"{hevbook.__version__}\"")
    assert "{{ version }}" in (ROOT / "book" / "intro.md").read_text()
