"""Keep the exporter's and the quantizer's known, harmless chatter off the user's terminal.

``torch.onnx.export(dynamo=True)`` and ``onnxruntime.quantization`` print, on every export of EchoTrack's
graphs, messages that need no action (listed at their call sites). :func:`quiet` silences exactly those;
anything else they report still reaches the user.
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Iterator, Sequence


class _DropMessages(logging.Filter):
    def __init__(self, prefixes: Sequence[str]) -> None:
        super().__init__()
        self.prefixes = tuple(prefixes)

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith(self.prefixes)


@contextlib.contextmanager
def quiet(loggers: Sequence[str] = (), future_warnings: Sequence[str] = (),
          root_messages: Sequence[str] = ()) -> Iterator[None]:
    """Within: the named ``loggers`` pass errors only, ``FutureWarning``s whose message matches one of the
    ``future_warnings`` regular expressions are not shown, and records logged on the root logger that start
    with one of ``root_messages`` are dropped. Everything is restored on exit."""
    named = [logging.getLogger(name) for name in loggers]
    levels = [logger.level for logger in named]
    drop = _DropMessages(root_messages)
    for logger in named:
        logger.setLevel(logging.ERROR)
    logging.getLogger().addFilter(drop)
    try:
        with warnings.catch_warnings():
            for pattern in future_warnings:
                warnings.filterwarnings("ignore", message=pattern, category=FutureWarning)
            yield
    finally:
        logging.getLogger().removeFilter(drop)
        for logger, level in zip(named, levels):
            logger.setLevel(level)
