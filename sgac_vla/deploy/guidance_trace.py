"""Reading a guidance handle's trace on hardware: which chunks were actually guided.

The handles record one trace entry per sampled chunk, in two shapes:

* velocity / ε guidance (:mod:`sgac_vla.diffusion`): ``path`` is ``"unguided"`` when the chunk had no past
  (first chunk of an episode, ``w = 0``) and the evaluation path (``"cached"``, ``"batched"``...) otherwise;
* activation steering (:mod:`sgac_vla.hooks.steering`): ``steered`` says whether any chosen block was steered.
  On π0 / π0.5 / SmolVLA the steered blocks are the VLM's, which run once per chunk (the prefix), so there
  too one entry is one chunk.
"""

from collections.abc import Mapping
from typing import Any

from sgac_vla.handle import GuidanceHandle

__all__ = ["chunk_was_guided", "guidance_summary"]


def chunk_was_guided(entry: Mapping[str, Any]) -> bool:
    """True when the trace ``entry`` of one chunk was self-guided (either trace shape above).

    Raises:
        ValueError: ``entry`` has neither a ``path`` nor a ``steered`` field.
    """
    if "steered" in entry:
        return bool(entry["steered"])
    if "path" in entry:
        return entry["path"] != "unguided"
    raise ValueError(f"guidance trace entry has neither 'path' nor 'steered': {dict(entry)!r}")


def guidance_summary(handle: GuidanceHandle) -> dict[str, Any]:
    """``method``, ``w``, ``chunks`` (trace entries since the last reset) and ``guided_chunks``."""
    trace = handle.trace
    return {
        "method": handle.method,
        "w": handle.w,
        "chunks": len(trace),
        "guided_chunks": sum(1 for entry in trace if chunk_was_guided(entry)),
    }
