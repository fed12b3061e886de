"""The documentation site builds with `mkdocs build --strict` (mkdocs.yml, docs/, docs/hooks.py).

The hook generates one API page per public module, one page per studies/<name>/README.md and
one page per notebook; the test checks that each of them reached the built site.
"""

import os
import pkgutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _public_modules():
    names = ["granular_jax"]

    def walk(path, prefix):
        for info in pkgutil.iter_modules([str(path)]):
            if info.name.startswith("_"):
                continue
            names.append(f"{prefix}.{info.name}")
            if info.ispkg:
                walk(path / info.name, f"{prefix}.{info.name}")

    walk(ROOT / "granular_jax", "granular_jax")
    return names


def test_site_builds_strict(tmp_path):
    site = tmp_path / "site"
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]

    for page in ("getting-started", "concepts", "continuum", "dem", "calibration", "debias", "open-chute",
                 "nonlocal", "lammps", "scaling", "benchmarks"):
        assert (site / page / "index.html").is_file(), page

    api = site / "api"
    assert (api / "index.html").is_file()
    for mod in _public_modules():
        html = api / mod / "index.html"
        assert html.is_file(), mod
        assert 'class="doc doc-' in html.read_text(encoding="utf-8"), f"{mod}: mkdocstrings rendered nothing"

    studies = sorted(p.parent.name for p in (ROOT / "studies").glob("*/README.md"))
    assert studies, "no study has a README.md"
    for name in studies:
        assert (site / "studies" / name / "index.html").is_file(), name

    for nb in (ROOT / "notebooks").glob("*.ipynb"):
        assert (site / "notebooks" / nb.stem / "index.html").is_file(), nb.name

    for fig in ("figure2.png", "figure3.png", "figure4.png"):
        assert (site / fig).is_file(), fig
