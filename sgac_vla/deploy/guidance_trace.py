"""Reading a guidance handle's trace on hardware: which chunks were actually guided.

Every handle records one :class:`~sgac_vla.handle.GuidanceTrace` per model call: for velocity / ε guidance
one per sampled chunk (``guided`` is False when the chunk had no past yet or ``w = 0``); for activation
steering one per pass through the steered blocks (on π0 / π0.5 / SmolVLA the steered blocks are the VLM's,
which run once per chunk, the prefix, so there too one entry is one chunk).
"""

from sgac_vla.handle import GuidanceHandle, GuidanceTrace

__all__ = ["chunk_was_guided", "guidance_summary"]


def chunk_was_guided(entry: GuidanceTrace) -> bool:
    """True when the trace ``entry`` of one chunk was self-guided."""
    return entry.guided


def guidance_summary(handle: GuidanceHandle) -> dict[str, object]:
    """``method``, ``w``, ``chunks`` (trace entries since the last reset) and ``guided_chunks``."""
    trace = handle.trace
    return {
        "method": handle.method,
        "w": handle.w,
        "chunks": len(trace),
        "guided_chunks": sum(1 for entry in trace if entry.guided),
    }
