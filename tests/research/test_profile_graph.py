"""research/profile_graph.py: it records the real inputs of a graph and profiles it per op type."""

import onnx

import profile_graph
from echotrack.models import DEFAULT_DIR


def test_records_the_graph_inputs_of_each_frame_and_profiles_its_op_types():
    feeds = profile_graph.record_feeds(DEFAULT_DIR, "fusion", threads=1, frames=2)
    graph = onnx.load(str(DEFAULT_DIR / "fusion.onnx")).graph
    assert len(feeds) == 2 and all(set(f) == {i.name for i in graph.input} for f in feeds)
    assert not (feeds[0]["visual_tokens"] == feeds[1]["visual_tokens"]).all()  # two different frames
    ops = profile_graph.profile_ops(DEFAULT_DIR / "fusion.onnx", feeds, threads=1)
    names = [op for op, _, _ in ops]
    assert len(names) == len(set(names)) and "MatMul" in {n.op_type for n in graph.node}
    assert all(ms >= 0 and calls > 0 for _, ms, calls in ops) and sum(ms for _, ms, _ in ops) > 0
    assert [ms for _, ms, _ in ops] == sorted((ms for _, ms, _ in ops), reverse=True)
