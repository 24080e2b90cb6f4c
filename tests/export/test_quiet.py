"""export/quiet.py: the exporter's and quantizer's known chatter is silenced, nothing else, and only within."""

import logging
import warnings

import torch
from torch import nn

from export.onnx_export import GraphSpec, export_graph
from export.quiet import quiet


def test_named_loggers_pass_errors_only_within_and_their_levels_come_back(caplog):
    caplog.set_level(logging.WARNING)
    chatty = logging.getLogger("echotrack-test.chatty")
    chatty.setLevel(logging.INFO)
    with quiet(loggers=["echotrack-test.chatty"]):
        chatty.warning("harmless")
        chatty.error("real trouble")
        logging.getLogger("echotrack-test.other").warning("someone else")
    chatty.warning("after")
    assert [r.getMessage() for r in caplog.records] == ["real trouble", "someone else", "after"]
    assert chatty.level == logging.INFO


def test_root_messages_with_a_listed_start_are_dropped_and_others_kept(caplog):
    caplog.set_level(logging.WARNING)
    with quiet(root_messages=["Please consider"]):
        logging.getLogger().warning("Please consider to run pre-processing")
        logging.getLogger().warning("a different warning")
    logging.getLogger().warning("Please consider, again")
    assert [r.getMessage() for r in caplog.records] == ["a different warning", "Please consider, again"]


def test_only_the_matching_future_warnings_are_hidden():
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with quiet(future_warnings=[r"old thing is deprecated"]):
            warnings.warn("old thing is deprecated", FutureWarning, stacklevel=1)
            warnings.warn("another thing changes", FutureWarning, stacklevel=1)
            warnings.warn("old thing is deprecated", UserWarning, stacklevel=1)
        warnings.warn("old thing is deprecated", FutureWarning, stacklevel=1)
    assert [(str(w.message), w.category) for w in seen] == [
        ("another thing changes", FutureWarning), ("old thing is deprecated", UserWarning),
        ("old thing is deprecated", FutureWarning)]


class _Attention(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.attention = nn.MultiheadAttention(16, 2, batch_first=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.attention(x, x, x, need_weights=False)[0]


def test_export_graph_shows_no_exporter_deprecation_warning(tmp_path):
    spec = GraphSpec("attention", _Attention().eval(), (torch.randn(1, 5, 16),), ["x"], ["y"], [{}])
    with warnings.catch_warnings(record=True) as raw:
        warnings.simplefilter("always")
        torch.onnx.export(spec.module, spec.example_inputs, str(tmp_path / "raw.onnx"), dynamo=True,
                          opset_version=18, verbose=False, report=False)
    with warnings.catch_warnings(record=True) as ours:
        warnings.simplefilter("always")
        export_graph(spec, tmp_path / "attention.onnx")

    def exporter_warnings(seen):
        return [w for w in seen if w.category is FutureWarning and "LeafSpec" in str(w.message)]

    assert exporter_warnings(raw)  # the exporter itself does warn
    assert not exporter_warnings(ours)
