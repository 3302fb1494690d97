"""The results page's modules: each imports, and the page's text is rendered, without importing matplotlib (only a
drawn figure needs it); the paper's quoted tables and claims are one consistent table."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MODULES = ("study", "merge", "render", "plots", "runner", "report")
STUDIES = ("dev_ddim30", "realtime_expert")  # a table and a sweep, both with committed traces


def test_the_reporting_modules_and_the_page_text_do_not_import_matplotlib(tmp_path: Path) -> None:
    for name in STUDIES:  # the committed records and traces, without their figures
        shutil.copytree(REPO / "docs" / "results" / name, tmp_path / "results" / name,
                        ignore=shutil.ignore_patterns("*.png"))
    script = "\n".join([
        "import sys",
        "from pathlib import Path",
        *(f"import eval_libero.reporting.{m}" for m in MODULES),
        "assert 'matplotlib' not in sys.modules, 'a reporting module imports matplotlib'",
        "from eval_libero.reporting.merge import load_studies",
        "from eval_libero.reporting.render import render_page",
        f"page = render_page(load_studies(Path({str(tmp_path / 'results')!r})), Path({str(tmp_path)!r}), plots=False)",
        "assert 'matplotlib' not in sys.modules, 'rendering the page text imports matplotlib'",
        "print(page)",
    ])
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert all(f"`{name}`" in done.stdout for name in STUDIES)  # both studies are on the page
    assert not list((tmp_path / "results").glob("*/*.png"))  # and no figure was drawn


def test_every_paper_claim_is_under_a_quoted_table_and_every_table_has_claims() -> None:
    from eval_libero.reporting.render import PAPER_CLAIMS, PAPER_TABLES, PaperTable

    names = [t.name for t in PAPER_TABLES]
    assert len(set(names)) == len(names)
    assert {c.table for c in PAPER_CLAIMS} == set(names)
    with pytest.raises(ValueError, match="paper table 'T', row 'x': 1 values for 2 levels"):
        PaperTable("T", "", (0, 1), (("x", (0.5,)),), False, "")
