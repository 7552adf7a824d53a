"""The released package: the wheel holds only ``hevbook``, installs into a fresh virtual
environment from the tested lock, and works there away from the checkout.

The wheel is built from a copy of the checkout's files (so the build leaves nothing behind in
the checkout), installed into a new virtual environment in a temporary directory with its
declared dependencies constrained to ``requirements.txt`` (the tested versions; the CPU build of
torch among them), and used from a directory outside the checkout: every env in every frame is
made and stepped, one camera frame is rendered, and the ``hevbook`` command answers ``--help``,
``--version`` and ``envs``.

This takes a minute or two; ``HEVBOOK_SKIP_WHEEL=1`` skips it for a quick local run.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

import hevbook

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(
    os.environ.get("HEVBOOK_SKIP_WHEEL") == "1",
    reason="HEVBOOK_SKIP_WHEEL=1: the wheel is not built, installed and tried in a fresh venv")

#: what the wheel may hold besides the package: its metadata directory
DIST_INFO = f"hevbook-{hevbook.__version__}.dist-info/"


def _run(cmd, cwd, env=None, timeout=600):
    proc = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, (f"{' '.join(map(str, cmd))} exited {proc.returncode}\n"
                                  f"stdout:\n{proc.stdout[-4000:]}\nstderr:\n{proc.stderr[-4000:]}")
    return proc.stdout


def _checkout_files() -> list[str]:
    """The checkout's files: tracked, and untracked ones git does not ignore."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others",
                              "--exclude-standard"], cwd=ROOT, capture_output=True, check=True,
                             timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    return [f for f in out.decode().split("\0") if f and (ROOT / f).is_file()]


def _clean_env(**extra) -> dict:
    """The environment of a process that must not see the checkout or this venv."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME", "PYTHONSTARTUP")}
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel, built with the venv's setuptools from a copy of the checkout."""
    src = tmp_path_factory.mktemp("src")
    files = _checkout_files()
    if files:
        for f in files:
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, src / f)
    else:  # not a git checkout (an sdist, say): copy the tree without build outputs
        shutil.copytree(ROOT, src, dirs_exist_ok=True, ignore=shutil.ignore_patterns(
            ".git", ".venv", "venv*", "_build", "build", "dist", "*.egg-info", "__pycache__"))
    out = tmp_path_factory.mktemp("dist")
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
          "--quiet", "-w", out, src], cwd=src)
    (path,) = out.glob("hevbook-*.whl")
    return path


def test_wheel_holds_only_the_package(wheel):
    assert wheel.name.startswith(f"hevbook-{hevbook.__version__}-py3-none-any")
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        metadata = zf.read(DIST_INFO + "METADATA").decode()
        entry_points = zf.read(DIST_INFO + "entry_points.txt").decode()
    stray = [n for n in names if not (n.startswith("hevbook/") or n.startswith(DIST_INFO))]
    assert not stray, f"the wheel holds files outside the package: {stray}"
    for top in ("book/", "tests/", "results/", ".ci/"):
        assert not any(n.startswith(top) for n in names)
    # every module of the package, subpackages included, and no compiled leftovers
    modules = {p.relative_to(ROOT).as_posix() for p in (ROOT / "hevbook").rglob("*.py")}
    assert modules <= set(names), f"modules missing from the wheel: {sorted(modules - set(names))}"
    assert not any(n.endswith(".pyc") for n in names)
    assert f"Version: {hevbook.__version__}" in metadata.splitlines()
    assert "hevbook = hevbook.cli:main" in entry_points


def test_wheel_installs_and_runs_outside_the_checkout(wheel, tmp_path):
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", venv], cwd=tmp_path)
    python, command = venv / "bin" / "python", venv / "bin" / "hevbook"
    # the declared dependencies, held to the tested versions (torch: the CPU build)
    _run([python, "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
          "-c", ROOT / "requirements.txt", wheel], cwd=tmp_path, env=_clean_env(), timeout=900)
    work = tmp_path / "work"
    work.mkdir()
    env = _clean_env(HEVBOOK_PROFILE="ci", MPLBACKEND="Agg")
    script = textwrap.dedent("""
        import os, sys
        import numpy as np
        import hevbook
        from hevbook.render import SceneRenderer

        assert hevbook.__file__.startswith(sys.prefix), hevbook.__file__
        for name in hevbook.ENV_NAMES:
            for frame in hevbook.FRAMES:
                env = hevbook.make_env(name, frame=frame)
                obs, _ = env.reset(seed=0)
                for t in range(5):
                    if not env.agents:
                        break
                    obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
                env.close()
            env = hevbook.make_env(name)
            env.reset(seed=0)
            images = SceneRenderer(env).render_agent(0)
            assert images.dtype == np.uint8 and images.ndim == 4 and images.shape[-1] == 3
            assert images.std() > 0, name
            print(name, "ok", images.shape)
        print("installed at", os.path.dirname(hevbook.__file__))
    """)
    out = _run([python, "-c", script], cwd=work, env=env)
    for name in hevbook.ENV_NAMES:
        assert f"{name} ok" in out
    assert str(ROOT) not in out
    assert "usage: hevbook" in _run([command, "--help"], cwd=work, env=env)
    assert _run([command, "--version"], cwd=work, env=env).strip() \
        == f"hevbook {hevbook.__version__}"
    listing = _run([command, "envs"], cwd=work, env=env)
    for name in hevbook.ENV_NAMES:
        assert f"{name}:" in listing
