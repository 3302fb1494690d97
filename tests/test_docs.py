"""The documentation: docstrings the API reference shows, README.md, the site's links and pages, and the words
the project does not speak of itself with.

* Every name a documented module exports (its ``__all__``; the modules are those the ``::: module`` lines of
  ``docs/api/*.md`` render) has a non-empty docstring, read the way the reference reads it (griffe, statically: a
  constant's docstring is the string literal after its assignment), and every documented module has one.
* README.md has at most 100 lines, and every relative link and image in it resolves to a committed file (and, with
  an anchor, to a heading of that file, by GitHub's anchor rules, which the site uses too).
* No git-tracked text file outside docs/history/ speaks of a session or an issue by number.
* The getting-started example prints what its page shows.
* The site builds with ``mkdocs build --strict`` (every link and anchor resolves), every exported name has an
  anchor in the built API reference, and in a headless Chromium the start page, the API reference and the results
  page load with no console error, no failed request and every figure decoded.
"""

from __future__ import annotations

import functools
import http.server
import importlib
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
API_PAGES = ROOT / "docs" / "api"

PENDING_DOCSTRINGS: set[str] = set()
"""Names allowed to lack a docstring for now (none)."""

FORBIDDEN = re.compile(r"(?i)\b(session|issue)\s+#?[0-9]")
"""A session or an issue named by number: the project speaks of studies, commits and dates instead."""


def documented_modules() -> list[str]:
    """The modules the API reference renders: the ``::: module`` lines of docs/api/*.md that name a module."""
    names = []
    for page in sorted(API_PAGES.glob("*.md")):
        names += re.findall(r"^::: ([\w.]+)\s*$", page.read_text(encoding="utf-8"), flags=re.M)
    return sorted(set(names))


@functools.cache
def _griffe_packages() -> dict[str, object]:
    import griffe

    loader = griffe.GriffeLoader(search_paths=[str(ROOT)])
    packages = {name: loader.load(name) for name in ("sgac_vla", "eval_libero")}
    loader.resolve_aliases(implicit=True, external=False)
    return packages


def _griffe_object(path: str):
    package = _griffe_packages()[path.split(".")[0]]
    return package if path == package.path else package[path[len(package.path) + 1 :]]


def _docstring(obj) -> str:
    target = obj.final_target if obj.is_alias else obj
    return target.docstring.value.strip() if target.docstring else ""


def _exported(module_path: str) -> dict[str, str]:
    """``name → canonical path`` of every name in the module's ``__all__`` (lazy ``_WHERE`` names included)."""
    module = _griffe_object(module_path)
    if module.exports is None:
        return {}
    out, lazy = {}, None
    for entry in module.exports:
        name = entry if isinstance(entry, str) else entry.name
        if name in module.members:
            member = module.members[name]
            out[name] = (member.final_target if member.is_alias else member).path
        else:
            if lazy is None:  # a package whose names load on first use (``__getattr__`` over ``_WHERE``)
                lazy = getattr(importlib.import_module(module_path), "_WHERE", {})
            out[name] = f"{lazy[name]}.{name}" if name in lazy else ""
    return out


def test_the_reference_documents_the_library_s_public_modules() -> None:
    modules = documented_modules()
    for required in (
        "sgac_vla", "sgac_vla.execution", "sgac_vla.executors", "sgac_vla.guidance", "sgac_vla.diffusion",
        "sgac_vla.deploy", "eval_libero.methods",
    ):
        assert required in modules, f"docs/api/*.md renders no `::: {required}`"


def test_every_documented_module_and_exported_name_has_a_docstring() -> None:
    missing, unknown = set(), []
    for module_path in documented_modules():
        if not _docstring(_griffe_object(module_path)):
            missing.add(module_path)
        for name, target in _exported(module_path).items():
            if not target:
                unknown.append(f"{module_path}.{name}")
            elif not _docstring(_griffe_object(target)):
                missing.add(target)
    assert not unknown, f"exported in __all__ but not defined: {unknown}"
    assert not missing - PENDING_DOCSTRINGS, f"no docstring: {sorted(missing - PENDING_DOCSTRINGS)}"
    assert not PENDING_DOCSTRINGS - missing, (
        f"these have a docstring now: remove them from PENDING_DOCSTRINGS: {sorted(PENDING_DOCSTRINGS - missing)}"
    )


def _rst_markdown():
    spec = importlib.util.spec_from_file_location("rst_markdown", ROOT / "docs" / "_ext" / "rst_markdown.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_reference_renders_rst_tables_literal_blocks_and_roles_as_markdown() -> None:
    convert = _rst_markdown().to_markdown
    table = (
        "Intro:\n\n=====  ==========\nname   what\n=====  ==========\n"
        "``a``  first, which\n       goes on\n``b``  x | y\n=====  ==========\n\nEnd."
    )
    assert convert(table) == (
        "Intro:\n\n| name | what |\n|---|---|\n| ``a`` | first, which goes on |\n| ``b`` | x \\| y |\n\nEnd."
    )
    headless = "=====  ====\n``a``  one\n=====  ===="
    assert convert(headless) == "|  |  |\n|---|---|\n| ``a`` | one |"
    literal = convert("Use it::\n\n    x = f(1)\n      y\n\nAfter.")
    assert literal == "Use it:\n\n```python\nx = f(1)\n  y\n```\n\nAfter."
    assert convert("see :func:`guide`, :class:`~sgac_vla.execution.driver.ChunkDriver`, :mod:`.source`") == (
        "see `guide`, `ChunkDriver`, `source`"
    )
    plain = "Args:\n    w: weight (≥ 0).\n\nReturns:\n    The handle."
    assert convert(plain) == plain


# --------------------------------------------------------------------------------------------------------- README
def github_anchor(heading: str) -> str:
    """A Markdown heading's anchor as GitHub (and the site, mkdocs.yml's ``toc.slugify``) writes it."""
    from pymdownx.slugs import slugify

    html = re.sub(r"`([^`]*)`", r"<code>\1</code>", heading)
    return slugify(case="lower")(html, "-")


def relative_links(markdown: str) -> list[str]:
    """The targets of the inline links and images of ``markdown`` that are relative (no scheme, not a bare anchor)."""
    text = re.sub(r"```.*?```", "", markdown, flags=re.S)  # code blocks hold no links
    targets = re.findall(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)", text)
    return [t for t in targets if not re.match(r"^[a-z][a-z0-9+.-]*:", t, flags=re.I)]


def broken_links(page: Path) -> list[str]:
    broken = []
    for target in relative_links(page.read_text(encoding="utf-8")):
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.is_file():
            broken.append(f"{target}: no file {file}")
        elif anchor and file.suffix == ".md":
            headings = re.findall(r"^#{1,6}\s+(.+?)\s*$", file.read_text(encoding="utf-8"), flags=re.M)
            if anchor not in {github_anchor(h) for h in headings}:
                broken.append(f"{target}: no heading with anchor #{anchor} in {file.name}")
    return broken


def test_the_readme_is_short_and_its_links_resolve() -> None:
    readme = ROOT / "README.md"
    lines = readme.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 100, f"README.md has {len(lines)} lines; at most 100 (move the rest to the site)"
    assert relative_links(readme.read_text(encoding="utf-8")), "README.md links into the site"
    assert not broken_links(readme), broken_links(readme)


def test_the_link_checker_finds_a_broken_file_and_a_broken_anchor(tmp_path: Path) -> None:
    (tmp_path / "a.md").write_text("# Title\n\n## One (`x`)\n", encoding="utf-8")
    page = tmp_path / "README.md"
    page.write_text(
        "[ok](a.md) [ok](a.md#one-x) [bad](b.md) [bad](a.md#two) [web](https://example.org/x) ![img](c.png)\n"
        "```\n[not a link](nowhere.md)\n```\n",
        encoding="utf-8",
    )
    assert [b.split(":")[0] for b in broken_links(page)] == ["b.md", "a.md#two", "c.png"]


# ------------------------------------------------------------------------------------------ sessions and issues
def _tracked_text_files() -> Iterator[Path]:
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    for name in listed.decode().split("\0"):
        if not name or name.startswith("docs/history/") or name.endswith(".gz"):
            continue
        if name.startswith("docs/results/") and name.endswith(".jsonl"):
            continue  # records: their keys are data
        path = ROOT / name
        if path.is_file():
            yield path


def forbidden_lines(path: Path) -> list[str]:
    data = path.read_bytes()
    if b"\0" in data[:8192]:
        return []  # binary
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return []
    return [f"{path.relative_to(ROOT)}:{n}: {line.strip()}" for n, line in enumerate(text.splitlines(), 1)
            if FORBIDDEN.search(line)]


def test_no_tracked_file_names_a_session_or_an_issue_by_number() -> None:
    hits = [hit for path in _tracked_text_files() for hit in forbidden_lines(path)]
    assert not hits, "name the study, commit or date instead:\n" + "\n".join(hits)


def test_the_pattern_catches_what_it_should() -> None:
    # the word and the number are joined here, so that this file itself does not hold them
    for text in (" ".join(parts) for parts in (("in session", "3 we"), ("Issue", "#12"), ("see issue ", "7"))):
        assert FORBIDDEN.search(text), text
    for text in ("the session's time", "the issue's target", "a new session starts", "session-scoped fixture"):
        assert not FORBIDDEN.search(text), text


# ------------------------------------------------------------------------------------------ getting started
@pytest.mark.slow
def test_the_getting_started_example_prints_what_its_page_shows() -> None:
    example = ROOT / "docs" / "examples" / "getting_started.py"
    shown = ROOT / "docs" / "examples" / "getting_started.out"
    page = (ROOT / "docs" / "index.md").read_text(encoding="utf-8")
    assert '--8<-- "docs/examples/getting_started.py' in page and '--8<-- "docs/examples/getting_started.out"' in page
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    run = subprocess.run([sys.executable, str(example)], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-4000:]
    assert run.stdout == shown.read_text(encoding="utf-8")


# ------------------------------------------------------------------------------------------ the built site
@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The site, built with ``mkdocs build --strict`` (a warning fails the build) into a temporary folder."""
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    build = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--quiet", "--site-dir", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )
    assert build.returncode == 0, build.stdout[-4000:] + build.stderr[-4000:]
    return out


@pytest.mark.slow
def test_every_exported_name_has_an_anchor_in_the_built_reference(site: Path) -> None:
    html = "".join(p.read_text(encoding="utf-8") for p in (site / "api").glob("*.html"))
    ids = set(re.findall(r'id="([\w.]+)"', html))
    absent = []
    for module_path in documented_modules():
        for name, target in _exported(module_path).items():
            if target in PENDING_DOCSTRINGS:
                continue  # the reference shows no name without a docstring (mkdocs.yml: show_if_no_docstring)
            if target not in ids and f"{module_path}.{name}" not in ids:
                absent.append(target or f"{module_path}.{name}")
    assert not absent, f"exported but not shown in the API reference: {absent}"


def chromium_path() -> str | None:
    """A headless Chromium: ``$SGAC_CHROMIUM``, else Debian's ``chromium-headless-shell`` or ``chromium`` on PATH,
    else ``None`` (playwright's own download, when it is installed)."""
    if os.environ.get("SGAC_CHROMIUM"):
        return os.environ["SGAC_CHROMIUM"]
    return next((p for p in map(shutil.which, ("chromium-headless-shell", "chromium")) if p), None)


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    """Serves the built site without logging every request."""

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - the base class's name
        pass


@pytest.fixture(scope="module")
def served(site: Path) -> Iterator[str]:
    """The built site over HTTP on a free loopback port (the pages load their scripts and search index by URL)."""
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_QuietHandler, directory=str(site)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.slow
@pytest.mark.parametrize(
    ("page", "heading", "min_figures"),
    [("index.html", "Getting started", 0), ("api/index.html", "API reference", 0),
     ("api/execution.html", "sgac_vla.execution", 0), ("RESULTS.html", "Results", 20)],
)
def test_a_page_renders_in_a_browser_with_no_error_and_every_figure_loaded(
    served: str, page: str, heading: str, min_figures: int
) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox"])
        try:
            tab = browser.new_page()
            problems: list[str] = []
            tab.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
            tab.on("pageerror", lambda e: problems.append(f"page error: {e}"))
            tab.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))
            tab.on("response", lambda r: problems.append(f"HTTP {r.status}: {r.url}") if r.status >= 400 else None)
            tab.goto(f"{served}/{page}", wait_until="networkidle")
            assert tab.locator("h1").first.inner_text().strip().rstrip("¶").strip() == heading
            images = tab.evaluate(
                "() => Array.from(document.images).map(i => [i.getAttribute('src'), i.complete && i.naturalWidth > 0])"
            )
            assert not problems, problems
        finally:
            browser.close()
    assert [src for src, ok in images if not ok] == [], "figures that did not load"
    assert sum(ok for _, ok in images) >= min_figures, f"{page}: {len(images)} figures, expected ≥ {min_figures}"
