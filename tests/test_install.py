"""How ``pip install -e .`` installs us: run from the folder above a clone named ``jaxadapter`` (or from a script
beside it), Python finds that folder first, as a namespace package ``jaxadapter`` whose ``data/`` (the demo's
output) would stand in for ``jaxadapter.data``. Only a regular package on ``sys.path`` wins over a namespace
portion, so the editable install must put the clone on ``sys.path`` (a ``.pth`` line), not an import hook."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

BUILD = "import sys; from setuptools import build_meta; print(build_meta.build_editable(sys.argv[1]))"
# what the .pth does at start-up, then the command as `python -m jaxadapter.predict --help` runs it
# (the checkout under test leaves sys.path first: where it is installed editable as a .pth path, it would be found
# before the copy's)
RUN = ("import os, runpy, site, sys; real = os.path.realpath(sys.argv[2]); "
       "sys.path[:] = [p for p in sys.path if not p or os.path.realpath(p) != real]; "
       "site.addsitedir(sys.argv[1]); import jaxadapter.data; "
       "print('from', jaxadapter.__file__, jaxadapter.data.__file__); "
       "sys.argv = ['predict', '--help']; runpy.run_module('jaxadapter.predict', run_name='__main__', alter_sys=True)")


def test_a_clone_named_jaxadapter_works_from_the_folder_above(tmp_path):
    clone = tmp_path / "jaxadapter"
    clone.mkdir()
    shutil.copytree(ROOT / "jaxadapter", clone / "jaxadapter", ignore=shutil.ignore_patterns("__pycache__"))
    for f in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / f, clone / f)
    (clone / "data" / "synthetic-demo").mkdir(parents=True)  # what the demo leaves in a clone
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-c", BUILD, str(wheels)], cwd=clone, env=env, check=True, capture_output=True)
    (wheel,) = wheels.glob("*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        pth = [n for n in names if n.endswith(".pth")]
        assert len(pth) == 1 and not any("finder" in n for n in names), names
        assert z.read(pth[0]).decode().strip() == str(clone)
        site_dir = tmp_path / "site"
        site_dir.mkdir()
        z.extract(pth[0], site_dir)
    p = subprocess.run([sys.executable, "-c", RUN, str(site_dir), str(ROOT)], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    pkg = clone / "jaxadapter"  # not the clone's root, nor its data/ folder
    assert p.stdout.splitlines()[0] == f"from {pkg / '__init__.py'} {pkg / 'data' / '__init__.py'}"
    assert "usage: python -m jaxadapter.predict" in p.stdout and p.stderr == ""
