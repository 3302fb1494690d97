"""The results page's command under its earlier name: ``python -m eval_libero.report`` runs
:mod:`eval_libero.reporting.report` (moved there with the other reporting modules), same arguments."""

from __future__ import annotations

from eval_libero.reporting.report import main

if __name__ == "__main__":
    raise SystemExit(main())
