"""Reporting: ``summary`` (tables and plots of one run), ``stats`` (paired comparisons), ``traces`` (per-step traces)
and docs/RESULTS.md from the committed records (``python -m eval_libero.reporting.report``, the command line only):
``study`` (a study's plan, typed), ``merge`` (reading, merging and pairing records), ``render`` (the page's
markdown), ``plots`` (its figures) and ``runner`` (``report run STUDY``)."""
