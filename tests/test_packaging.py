"""Installing rmjax installs the library only (issue 9, item 6).

The wheel is built from a copy of the checkout (no build isolation, no index: nothing is
downloaded) and must hold exactly one top-level package, ``rmjax``, with every module of
``rmjax/``; ``configs/``, ``launch/``, ``data_pipelines/`` and ``benchmarks/`` stay in the
checkout and are run from it (``python -m launch.<name>``).
"""

from __future__ import annotations

import pathlib
import shutil
import subprocess
import sys
import zipfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
COPIED = ("pyproject.toml", "README.md", "rmjax", "configs", "launch", "data_pipelines", "benchmarks")


def test_the_wheel_holds_only_the_rmjax_package(tmp_path):
    source = tmp_path / "src"
    source.mkdir()
    for name in COPIED:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        else:
            shutil.copy(path, source / name)
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
         str(source), "-w", str(tmp_path / "wheel")],
        capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    (wheel,) = (tmp_path / "wheel").glob("rmjax-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top_level = {name.split("/")[0] for name in names if ".dist-info/" not in name}
    assert top_level == {"rmjax"}, sorted(top_level)
    modules = {name for name in names if name.endswith(".py")}
    expected = {path.relative_to(ROOT).as_posix() for path in (ROOT / "rmjax").rglob("*.py")}
    assert modules == expected, (sorted(expected - modules), sorted(modules - expected))
