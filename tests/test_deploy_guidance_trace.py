"""Which chunks a guidance trace marks as guided, for both trace shapes."""

import pytest

from sgac_vla.deploy.guidance_trace import chunk_was_guided


@pytest.mark.parametrize(
    ("entry", "guided"),
    [
        ({"call": 1, "path": "unguided", "rows": 1}, False),
        ({"call": 2, "path": "cached", "rows": 1}, True),
        ({"call": 2, "path": "batched", "rows": 2}, True),
        ({"call": 0, "steered": False, "layers": [], "reason": "first call of the episode"}, False),
        ({"call": 1, "steered": True, "layers": [1], "reason": None}, True),
    ],
)
def test_chunk_was_guided_reads_both_trace_shapes(entry: dict, guided: bool) -> None:
    assert chunk_was_guided(entry) is guided


def test_chunk_was_guided_rejects_an_entry_of_unknown_shape_by_content() -> None:
    with pytest.raises(ValueError, match="neither 'path' nor 'steered'.*'call': 3"):
        chunk_was_guided({"call": 3})
