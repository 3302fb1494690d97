"""Benchmarks behind the harness's interface (:mod:`eval_libero.benchmarks.base`): one folder each, registered by
name (``libero_spatial``, ``pusht``), plus BID's action noise (:mod:`eval_libero.benchmarks.noise`) they share."""
