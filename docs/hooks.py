"""mkdocs hook: pages that are generated from the repository at build time.

- API reference: one page per public module of ``granular_jax`` (found by walking the package
  directory with :mod:`pkgutil`, nothing imported), each holding ``::: granular_jax.x`` for
  mkdocstrings. A module renamed or split needs no change here.
- Studies: one page per ``studies/<name>/README.md`` (a folder without one is skipped), plus
  ``studies/README.md`` as their index when it exists, with the images and small text files of
  the folder beside it. A relative link whose target does not end up on the site becomes plain
  text, so a study page can never break the strict build.
- Notebooks: ``notebooks/*.ipynb``, rendered by mkdocs-jupyter from their stored outputs.

The nav entries "API reference", "Studies" and "Notebooks" of mkdocs.yml are filled in here.
"""

from __future__ import annotations

import os
import pkgutil
import posixpath
import re
from pathlib import Path

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "granular_jax"
# files of a study folder that travel with its page (figures and small tables / scripts)
STUDY_ASSETS = {".png", ".svg", ".jpg", ".jpeg", ".gif", ".csv", ".txt", ".json", ".py", ".sh"}
STUDY_ASSET_MAX_BYTES = 2_000_000
GENERATED_PREFIXES = ("api/", "studies/", "notebooks/")
SKIP_DIRS = {"state", "__pycache__", ".ipynb_checkpoints"}

_LINK = re.compile(r"(!?)\[([^\]]*)\]\(([^)\s]+)(\s+\"[^\"]*\")?\)")


def public_modules() -> list[str]:
    """Every importable module of the package whose dotted name has no part starting with ``_``."""
    names = [PACKAGE]

    def walk(path: Path, prefix: str) -> None:
        for info in sorted(pkgutil.iter_modules([str(path)]), key=lambda m: m.name):
            if info.name.startswith("_"):
                continue
            name = f"{prefix}.{info.name}"
            names.append(name)
            if info.ispkg:
                walk(path / info.name, name)

    walk(ROOT / PACKAGE, PACKAGE)
    return [n for n in names if _parses(n)]


def _source(module: str) -> Path:
    path = ROOT.joinpath(*module.split("."))
    return path / "__init__.py" if path.is_dir() else path.with_suffix(".py")


def _parses(module: str) -> bool:
    """A module caught half-edited (a syntax error) gets no page rather than failing the build;
    the test suite reports the error itself."""
    import ast

    try:
        ast.parse(_source(module).read_text(encoding="utf-8"))
    except (OSError, SyntaxError, ValueError):
        return False
    return True


def module_summary(module: str) -> str:
    """The first sentence of a module's docstring, read from its source (nothing imported)."""
    import ast

    try:
        doc = ast.get_docstring(ast.parse(_source(module).read_text(encoding="utf-8"))) or ""
    except (OSError, SyntaxError, ValueError):
        return ""
    para = " ".join(doc.split("\n\n", 1)[0].split())
    first = re.split(r"(?<=[.:;])\s(?=[A-Z`])", para, maxsplit=1)[0].rstrip(":;")
    first = re.sub(r":[a-z]+:`~?([^`]+)`", r"`\1`", first).replace("``", "`")  # reST roles, literals
    if len(first) > 200:
        first = first[:197].rsplit(" ", 1)[0] + " ..."
    return first.replace("|", "/")  # a table cell: no pipes (an escaped one shows in code spans)


def study_folders() -> list[Path]:
    base = ROOT / "studies"
    if not base.is_dir():
        return []
    return sorted(p for p in base.iterdir() if p.is_dir() and (p / "README.md").is_file())


def notebooks() -> list[Path]:
    return sorted((ROOT / "notebooks").glob("*.ipynb"))


def _title(md_path: Path, fallback: str) -> str:
    for line in md_path.read_text(encoding="utf-8").splitlines():
        if line.startswith("# "):
            return line[2:].strip().strip("`")
    return fallback


def _notebook_title(path: Path) -> str:
    """The first markdown heading of a notebook (its file name if it has none)."""
    import json

    try:
        cells = json.loads(path.read_text(encoding="utf-8"))["cells"]
    except (OSError, ValueError, KeyError):
        return path.stem
    for cell in cells:
        if cell.get("cell_type") == "markdown":
            for line in "".join(cell.get("source", "")).splitlines():
                if line.startswith("#"):
                    return line.lstrip("#").strip().replace("$", "").replace("\\", "")
            break
    return path.stem


def _api_uri(module: str) -> str:
    return f"api/{module}.md"


def _api_nav(mods: list[str]) -> list[dict]:
    """The API pages as a nav tree: a subpackage is a section holding its own page and its modules."""
    packages = {m for m in mods for other in mods if other.startswith(m + ".")}

    def children(parent: str) -> list[dict]:
        out = []
        for m in mods:
            if m.rsplit(".", 1)[0] != parent or m == parent:
                continue
            if m in packages:
                out.append({m: [{m: _api_uri(m)}] + children(m)})
            else:
                out.append({m: _api_uri(m)})
        return out

    return [{PACKAGE: _api_uri(PACKAGE)}] + children(PACKAGE)


def on_config(config):
    nav = config.nav or []
    api = [{"Overview": "api/index.md"}] + _api_nav(public_modules())
    studies = []
    if (ROOT / "studies" / "README.md").is_file():
        studies.append({"Overview": "studies/README.md"})
    studies += [{_title(p / "README.md", p.name): f"studies/{p.name}/README.md"} for p in study_folders()]
    nbs = [{_notebook_title(p): f"notebooks/{p.name}"} for p in notebooks()]
    fill = {"API reference": api, "Studies": studies, "Notebooks": nbs}
    for i, entry in enumerate(nav):
        if isinstance(entry, dict):
            (key,) = entry.keys()
            if key in fill:
                nav[i] = {key: fill[key]} if fill[key] else None
    config.nav = [e for e in nav if e is not None]
    return config


@event_priority(100)  # before mkdocs-jupyter's on_files, so it sees the notebooks added here
def on_files(files: Files, config) -> Files:
    # API reference
    mods = public_modules()
    lines = ["# API reference", "", "Generated from the docstrings at build time, one page per public module.", ""]
    lines += ["| module | what it holds |", "|---|---|"]
    lines += [f"| [`{m}`]({m}.md) | {module_summary(m)} |" for m in mods]
    files.append(File.generated(config, "api/index.md", content="\n".join(lines) + "\n"))
    for m in mods:
        body = f"# `{m}`\n\n::: {m}\n"
        files.append(File.generated(config, _api_uri(m), content=body))

    # studies: README.md pages and their assets
    base = ROOT / "studies"
    if (base / "README.md").is_file():
        files.append(File.generated(config, "studies/README.md", abs_src_path=str(base / "README.md")))
    for folder in study_folders():
        for dirpath, dirnames, filenames in os.walk(folder):
            dirnames[:] = sorted(d for d in dirnames if d not in SKIP_DIRS and not d.startswith("."))
            for fn in sorted(filenames):
                p = Path(dirpath) / fn
                rel = p.relative_to(ROOT).as_posix()
                if fn == "README.md" and Path(dirpath) == folder:
                    files.append(File.generated(config, rel, abs_src_path=str(p)))
                elif p.suffix.lower() in STUDY_ASSETS and p.stat().st_size <= STUDY_ASSET_MAX_BYTES:
                    files.append(File.generated(config, rel, abs_src_path=str(p)))

    # notebooks
    for nb in notebooks():
        # a real File rooted at the repository (not File.generated): mkdocs-jupyter's NotebookFile
        # wrapper finds the source through src_dir
        files.append(File(f"notebooks/{nb.name}", src_dir=str(ROOT), dest_dir=config.site_dir,
                          use_directory_urls=config.use_directory_urls))
    return files


def on_page_markdown(markdown: str, page, config, files: Files) -> str:
    """Turn links to targets that are not on the site into plain text: every relative link of a
    study page (its README is written for the repository), and on the other pages the links into
    the generated sections (api/, studies/, notebooks/), whose pages come and go with the
    repository's modules, study folders and notebooks."""
    src = page.file.src_uri
    if not src.endswith(".md"):
        return markdown  # notebooks: mkdocs-jupyter renders them
    here = posixpath.dirname(src)
    only = None if src.startswith("studies/") else GENERATED_PREFIXES
    on_site = {f.src_uri for f in files}
    in_fence = False
    out = []
    for line in markdown.splitlines(keepends=True):
        if line.lstrip().startswith(("```", "~~~")):
            in_fence = not in_fence
        if not in_fence:
            line = _LINK.sub(lambda m: _fix_link(m, here, on_site, only), line)
        out.append(line)
    return "".join(out)


def _fix_link(m: re.Match, here: str, on_site: set[str], only) -> str:
    bang, text, target, _title_part = m.groups()
    if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith(("#", "/")):
        return m.group(0)
    path = target.split("#", 1)[0]
    resolved = posixpath.normpath(posixpath.join(here, path)) if path else ""
    if not path or resolved in on_site or (resolved + "/README.md") in on_site:
        return m.group(0)
    if only is not None and not resolved.startswith(only):
        return m.group(0)  # a hand-written page's own link: let mkdocs judge it
    if only is not None:
        return text  # a generated page that is gone: keep the words
    # not on the site: keep the words, name the repository path
    repo_path = resolved if not resolved.startswith("..") else path
    if bang:
        return f"*(figure `{repo_path}`: {text})*" if text else f"*(figure `{repo_path}`)*"
    return f"{text} (`{repo_path}`)" if text and text.strip("`") != repo_path else f"`{repo_path}`"
