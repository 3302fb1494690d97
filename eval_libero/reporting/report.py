"""docs/RESULTS.md, generated from the committed records of every study under docs/results/.

The command line, and nothing else: ``python -m eval_libero.reporting.report`` rewrites docs/RESULTS.md (and the plots
next to each study's records) from the study folders alone (:mod:`eval_libero.reporting.study` for what a study folder
holds); no number in the page is typed by hand but the paper's, quoted
(:data:`eval_libero.reporting.render.PAPER_TABLES`). ``--check`` exits 1 when the committed page differs from what the
data gives (a test runs it). ``run STUDY`` runs (or resumes) the study's ``sgac-eval`` commands into
``runs/studies/STUDY/<k>`` and merges their records into the study folder (:mod:`eval_libero.reporting.runner`);
``export STUDY --from DIR ...`` only merges (:func:`eval_libero.reporting.merge.export_records`). A merge never drops
a committed record; withdrawing one is an explicit edit of ``results.jsonl``. A malformed plan or record exits 2
with a message naming its file.

The page itself is :func:`eval_libero.reporting.render.render_page`; every comparison on it is paired (same task,
init state, seed and P): :mod:`eval_libero.reporting.stats`. A cell is *complete* when every planned episode has an
outcome; the page says which cells are not.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from eval_libero.reporting.merge import RESULTS_DIR, export_records, load_studies, load_study
from eval_libero.reporting.provenance import ORDER_PREFIX, UNCHECKED_ORDER
from eval_libero.reporting.render import PAGE, render_page
from eval_libero.reporting.runner import run_study

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m eval_libero.reporting.report [--check] | run STUDY [--workers N] | export STUDY --from DIR``."""
    parser = argparse.ArgumentParser(prog="python -m eval_libero.reporting.report", description=__doc__.splitlines()[0])
    parser.add_argument("--results", default=str(RESULTS_DIR), help="folder of study folders")
    parser.add_argument("--page", default=str(PAGE), help="page to write")
    parser.add_argument("--check", action="store_true", help="exit 1 when the page differs from what the data gives")
    sub = parser.add_subparsers(dest="command")
    run = sub.add_parser("run", help="run or resume a study's sgac-eval command, then export its records")
    run.add_argument("study")
    run.add_argument("--workers", type=int)
    run.add_argument("--allow-code", action="store_true", help="let the study's commands load py: policies (code)")
    run.add_argument("--allow-outside", action="store_true", help="let the study reach outside --results")
    exp = sub.add_parser("export", help="export a run's records into a study folder")
    exp.add_argument("study")
    exp.add_argument("--from", dest="sources", nargs="+", required=True, help="the sgac-eval --out folder(s)")
    args = parser.parse_args(argv)
    results_dir = Path(args.results)
    try:
        if args.command == "run":
            return run_study(
                args.study, args.workers, results_dir, allow_code=args.allow_code, allow_outside=args.allow_outside
            )
        if args.command == "export":
            study = load_study(results_dir / args.study)
            print(f"exported {export_records([Path(p) for p in args.sources], study.folder)} records")
            return 0
        page = render_page(load_studies(results_dir), Path(args.page).parent, plots=not args.check)
    except ValueError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    target = Path(args.page)
    if args.check:
        current = target.read_text(encoding="utf-8") if target.is_file() else ""
        if UNCHECKED_ORDER in page:  # no git history here: the committed page's order lines cannot be regenerated
            print(f"{target}: the order of events is not checked (no full git history)", file=sys.stderr)
            current, page = (_without_order_lines(text) for text in (current, page))
        if current != page:
            command = "python -m eval_libero.reporting.report"
            print(f"{target} is out of date with {results_dir}: run `{command}`", file=sys.stderr)
            return 1
        return 0
    target.write_text(page, encoding="utf-8")
    print(f"wrote {target}")
    return 0


def _without_order_lines(page: str) -> str:
    return "".join(line for line in page.splitlines(keepends=True) if not line.startswith(ORDER_PREFIX))


if __name__ == "__main__":
    raise SystemExit(main())
