"""Reporting: ``summary`` (tables and plots of one run), ``stats`` (paired comparisons) and ``report`` (docs/RESULTS.md
from the committed records: ``python -m eval_libero.reporting.report``)."""
