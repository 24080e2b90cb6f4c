"""Written queries, torch-free: the byte tokenizer of text mode (EchoTrack_RMOT, paper Sec. 5.4).

A sentence becomes ``[CLS] bytes [SEP]``: its UTF-8 bytes shifted by 3, so that 0 = [PAD], 1 = [CLS] and
2 = [SEP] (vocabulary 256 + 3), the bytes truncated so that the whole fits in ``max_tokens``. It needs no
vocabulary file, so a from-scratch BERT (``model.network.query_encoder.build_text_encoder``) trains on it and the
ONNX engine (``echotrack/engine.py``) tokenizes exactly as PyTorch did; ``model.network.query_encoder.ByteTokenizer``
wraps :func:`encode` for the PyTorch side.
"""

from __future__ import annotations

PAD_ID, CLS_ID, SEP_ID = 0, 1, 2
BYTE_OFFSET = 3  # byte b has id b + 3
VOCAB_SIZE = 256 + BYTE_OFFSET
TOKENIZER_KIND = "byte"  # the name in the exported manifest: {"kind": "byte", "max_tokens": N}


class TextError(ValueError):
    """A written query that cannot be used; the message says why, ``code`` names the problem for the
    service's error responses."""

    code = "text_invalid"


class TextEmptyError(TextError):
    """A written query with no character but spaces."""

    code = "text_empty"


def encode(sentence: str, max_tokens: int) -> list[int]:
    """``[CLS] bytes [SEP]`` token ids; the bytes are truncated so that the whole fits in ``max_tokens``
    (at least ``[CLS] [SEP]`` is returned)."""
    body = [b + BYTE_OFFSET for b in sentence.encode("utf-8")][: max(max_tokens - 2, 0)]
    return [CLS_ID, *body, SEP_ID]


def check_sentence(sentence: object) -> str:
    """``sentence`` itself if it is a string with a non-space character, else :class:`TextError`."""
    if not isinstance(sentence, str):
        raise TextError(f"the text query must be a string, got {type(sentence).__name__}")
    if not sentence.strip():
        raise TextEmptyError("the text query is empty (expected a sentence such as 'the red cars turning left')")
    return sentence
