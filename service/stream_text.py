"""Text (JSON control) messages of ``WS /v1/stream``, bounded before they are parsed.

A control message is a flat JSON object of a few fields, one of which may be a long string (an in-band
query's base64 audio). So a text message is refused, with an ``error`` naming the problem, when it is
longer than ``max_text_message_bytes`` characters (``message_too_large``), when it has more than
:data:`MAX_SKELETON_CHARS` characters outside its strings (a document of millions of tiny values, which
would expand to gigabytes of Python objects), or when it nests deeper than ``max_json_depth``
(``bad_message``; Python's JSON parser would otherwise recurse). Only then is it parsed. The stream calls
:func:`decode_control` and :func:`query_payload` in a worker thread for a large message, so parsing it and
decoding its base64 never hold the event loop up.
"""

from __future__ import annotations

import base64
import binascii
import json
import re
from typing import Any

from echotrack import wire

CONTROL_TYPES = wire.CLIENT_MESSAGE_TYPES
MAX_SKELETON_CHARS = 4096  # characters of a message outside its strings: braces, keys' quotes, commas, numbers
INLINE_CHARS = 64 * 1024  # a message up to this long is parsed on the event loop, a longer one in a thread
_STRING = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"', re.S)  # a JSON string literal (escapes included)
_ECHO_CHARS = 64  # of a client's value quoted back in an error message


class TextMessageError(ValueError):
    """A text message refused before or while parsing it: ``code`` and the message of the ``error`` reply."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code, self.message = code, message


def _skeleton(text: str) -> str | None:
    """``text`` with every string literal removed, or None once that is longer than MAX_SKELETON_CHARS."""
    parts, size, pos = [], 0, 0
    for match in _STRING.finditer(text):
        size += match.start() - pos
        if size > MAX_SKELETON_CHARS:
            return None
        parts.append(text[pos : match.start()])
        pos = match.end()
    if size + len(text) - pos > MAX_SKELETON_CHARS:
        return None
    parts.append(text[pos:])
    return "".join(parts)


def nesting_depth(skeleton: str) -> int:
    """The deepest nesting of ``[`` / ``{`` in a JSON text without its strings."""
    depth = deepest = 0
    for char in skeleton:
        if char in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif char in "]}":
            depth -= 1
    return deepest


def _not_json(text: str, exc: Exception | None = None) -> TextMessageError:
    if text.lstrip().startswith(("{", "[")):
        return TextMessageError("malformed_json" if exc else "bad_message",
                                f"text message is not valid JSON: {exc}" if exc else
                                f"text message has more than {MAX_SKELETON_CHARS} characters outside its strings; "
                                "a control message is a flat JSON object")
    return TextMessageError("text_not_binary", "text messages must be JSON control objects; send frames as binary "
                                               "messages (JPEG, PNG or WebP bytes)")


def decode_control(text: str, max_chars: int, max_depth: int) -> dict[str, Any]:
    """The JSON control object of a text message; :class:`TextMessageError` for one too long, too deep, not
    JSON or of an unknown ``type`` (see the module docstring)."""
    if len(text) > max_chars:
        raise TextMessageError("message_too_large", f"text message of {len(text)} characters exceeds the limit of "
                                                    f"{max_chars}")
    skeleton = _skeleton(text)
    if skeleton is None:
        raise _not_json(text)
    depth = nesting_depth(skeleton)
    if depth > max_depth:
        raise TextMessageError("bad_message", f"text message nests {depth} levels deep; a control message nests at "
                                              f"most {max_depth}")
    try:
        message = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise _not_json(text, exc) from None
    if not isinstance(message, dict) or message.get("type") not in CONTROL_TYPES:
        kind = message.get("type") if isinstance(message, dict) else type(message).__name__
        shown = repr(kind)
        shown = shown if len(shown) <= _ECHO_CHARS else shown[:_ECHO_CHARS] + "..."
        raise TextMessageError("unknown_message_type",
                               f"unknown control message type {shown}; expected one of {list(CONTROL_TYPES)}")
    return message


def query_payload(message: wire.QueryMessage, text_bytes) -> tuple[str, bytes, str]:
    """``(field, bytes, store kind)`` of an in-band ``query`` message (``text_bytes`` encodes a sentence);
    :class:`TextMessageError` (``bad_message``) naming what is wrong with it."""
    if message.text is not None:
        try:
            return "text", text_bytes(message.text), "text"
        except ValueError as exc:
            raise TextMessageError("bad_message", f"query 'text': {exc}") from None
    try:
        return "audio_b64", base64.b64decode(message.audio_b64 or "", validate=True), "audio"
    except (binascii.Error, ValueError):
        raise TextMessageError("bad_message", "query needs 'audio_b64': the audio file, base64-encoded") from None
