"""The torch-free byte tokenizer of text mode (echotrack/text.py), against a hand-computed reference."""

from __future__ import annotations

import pytest

from echotrack import text


def test_encode_is_cls_shifted_utf8_bytes_sep():
    assert text.encode("ab", 32) == [text.CLS_ID, ord("a") + 3, ord("b") + 3, text.SEP_ID] == [1, 100, 101, 2]
    assert text.encode("é", 32) == [1, 0xC3 + 3, 0xA9 + 3, 2]  # two UTF-8 bytes
    assert text.encode("", 32) == [1, 2]
    assert max(text.encode("\xff" * 3 + "\U0010ffff", 32)) < text.VOCAB_SIZE == 259


def test_encode_truncates_the_bytes_to_fit_max_tokens():
    assert text.encode("abcdef", 5) == [1, 100, 101, 102, 2]
    assert text.encode("aé", 3) == [1, 100, 2]
    assert text.encode("éa", 3) == [1, 0xC3 + 3, 2]  # bytes, not characters, are cut
    assert text.encode("abc", 1) == [1, 2]  # never less than [CLS] [SEP]


def test_check_sentence():
    assert text.check_sentence(" the red car ") == " the red car "  # returned as given
    for empty in ("", "  ", "\n\t"):
        with pytest.raises(text.TextError, match="empty"):
            text.check_sentence(empty)
    with pytest.raises(text.TextError, match="string"):
        text.check_sentence(b"the red car")
