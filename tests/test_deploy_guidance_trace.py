"""Which chunks a guidance trace marks as guided: every adapter records the same typed entry."""

import pytest
import torch
from torch import nn

from sgac_vla import GuidanceTrace, apply_self_guidance
from sgac_vla.deploy.guidance_trace import chunk_was_guided, guidance_summary


@pytest.mark.parametrize(
    ("entry", "guided"),
    [
        (GuidanceTrace(call=1, rows=1, w=1.0, path="unguided", guided=False, reason="no past yet"), False),
        (GuidanceTrace(call=2, rows=1, w=1.0, path="cached", guided=True), True),
        (GuidanceTrace(call=0, rows=1, w=1.0, path="cached", guided=False, reason="first call of the episode"), False),
        (GuidanceTrace(call=1, rows=2, w=1.0, path="batched", guided=True, layers=[1]), True),
    ],
)
def test_chunk_was_guided_reads_the_typed_entry(entry: GuidanceTrace, guided: bool) -> None:
    assert chunk_was_guided(entry) is guided


def test_summary_counts_the_guided_chunks_of_a_steered_model() -> None:
    model = nn.Module()
    model.layers = nn.ModuleList([nn.Linear(4, 4) for _ in range(2)])
    with apply_self_guidance(model, w=1.0, layers=[1], blocks=model.layers) as handle:
        for step in range(3):
            hidden = torch.full((1, 2, 4), float(step))
            for block in model.layers:
                hidden = block(hidden)
        summary = guidance_summary(handle)
    assert summary == {"method": "activation", "w": 1.0, "chunks": 3, "guided_chunks": 2}
