"""The run engine: what an evaluation runs and how.

``arms`` (an evaluation arm: a method name and parameters as one typed ``SGACConfig``), ``planning`` (episodes,
keys, seeds), ``loop`` (the one episode loop: N ≥ 1 environments per worker, every row driven by a
:class:`~sgac_vla.execution.ChunkDriver`), ``realtime`` (the harness's latency settings), ``pool`` / ``ray_backend``
(where loops run), ``records`` / ``schema`` (``results.jsonl``: the writer, resume, the one record schema),
``runner`` (the local backend's entry point), ``lock`` (one run per output folder), ``shutdown`` and ``progress``.
"""
