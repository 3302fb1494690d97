"""An offline SmolVLM (:mod:`sgac_vla.local_vlm`): the folder loads through transformers' Auto classes, its
tokenizer knows exactly the given words, and an image becomes (side / patch)² / 4 tokens."""

from __future__ import annotations

from pathlib import Path

import pytest


def test_written_smolvlm_loads_offline_and_tokenizes_its_words(tmp_path: Path) -> None:
    from transformers import AutoConfig, AutoProcessor

    from sgac_vla.local_vlm import BASE_TOKENS, SMOLVLM_SPECIAL_TOKENS, write_smolvlm

    words = ["pick", "up", "the", "bowl", "."]
    path = write_smolvlm(tmp_path / "vlm", words, text_width=32, text_depth=2, vision_width=16, vision_depth=1,
                         image_size=32, patch_size=8, lowercase=True)
    config = AutoConfig.from_pretrained(path)
    assert config.text_config.vocab_size == len(BASE_TOKENS) + len(SMOLVLM_SPECIAL_TOKENS) + len(words)
    assert config.text_config.intermediate_size == 128 and config.vision_config.num_hidden_layers == 1
    processor = AutoProcessor.from_pretrained(path)
    assert processor.image_seq_len == 4
    tokenizer = processor.tokenizer
    ids = tokenizer("Pick up the BOWL.", add_special_tokens=False)["input_ids"]
    assert tokenizer.convert_ids_to_tokens(ids) == ["pick", "up", "the", "bowl", "."]
    assert tokenizer.convert_ids_to_tokens(tokenizer("cup", add_special_tokens=False)["input_ids"]) == ["<unk>"]
    assert tokenizer.convert_tokens_to_ids("<image>") == config.image_token_id


def test_bad_sizes_and_repeated_words_are_refused(tmp_path: Path) -> None:
    from sgac_vla.local_vlm import write_smolvlm

    sizes = dict(text_width=32, text_depth=1, vision_width=16, vision_depth=1, patch_size=8)
    with pytest.raises(ValueError, match=r"image_size \(40\) must be a multiple of 2 × patch_size \(8\)"):
        write_smolvlm(tmp_path / "a", ["a"], image_size=40, **sizes)
    with pytest.raises(ValueError, match=r"text_width \(32\) must be divisible by text_heads \(3\)"):
        write_smolvlm(tmp_path / "b", ["a"], image_size=32, text_heads=3, **sizes)
    with pytest.raises(ValueError, match="words must be distinct"):
        write_smolvlm(tmp_path / "c", ["a", "a"], image_size=32, **sizes)
    with pytest.raises(ValueError, match="words must be distinct"):
        write_smolvlm(tmp_path / "d", ["<image>"], image_size=32, **sizes)
    assert not (tmp_path / "a").exists(), "nothing is written before the checks pass"
