"""research/ab_spin.py: both engines stream the demo clip every round and the medians summarise them."""

import ab_spin


def test_alternating_rounds_time_both_settings(capsys):
    summary = ab_spin.main(["--rounds", "2", "--frames", "2", "--threads", "1"])
    assert {n: len(v) for n, v in summary["fps"].items()} == {"spin": 2, "no spin": 2}
    assert all(f > 0 for v in summary["fps"].values() for f in v)
    assert 0 <= summary["spin_faster_rounds"] <= 2
    assert "round 2:" in capsys.readouterr().out
