"""research/average_weights.py: a soup is the element-wise mean of its runs, and refuses runs that do not fit."""

import pytest
import torch

import average_weights
from echotrack.config import load_config
from model.network.echotrack import build_echotrack
from model.training.train import load_trained


def _save_run(path, cfg, seed):
    torch.manual_seed(seed)
    model = build_echotrack(cfg)
    path.mkdir()
    torch.save({"model": model.state_dict(), "config": cfg.to_dict(), "epoch": 1}, path / "model.pt")
    return model.state_dict()


def test_the_soup_is_the_mean_of_the_runs_and_loads_as_a_run(tmp_path, capsys):
    cfg = load_config("tiny")
    a = _save_run(tmp_path / "a", cfg, 0)
    b = _save_run(tmp_path / "b", cfg.replace(**{"tracker.refer_threshold": 0.3, "train.lr": 1e-5}), 1)
    out = average_weights.main(["--runs", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "soup")])
    assert "note:" not in capsys.readouterr().out  # train and tracker settings are not the architecture
    model, soup_cfg = load_trained(out)
    state = model.state_dict()
    floats = [k for k, v in a.items() if v.is_floating_point() and not torch.equal(v, b[k])]
    assert floats  # the two runs differ, so the test compares something
    for key in floats:
        torch.testing.assert_close(state[key], (a[key] + b[key]) / 2)
    assert soup_cfg.tracker == cfg.tracker  # the first run's thresholds, to be tuned again
    with pytest.raises(SystemExit, match="exists"):
        average_weights.main(["--runs", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)])


def test_a_zero_initialised_switch_is_averaged_with_zeros_only_when_asked(tmp_path, capsys):
    cfg = load_config("tiny")
    moving = cfg.replace(**{"heads.refer_motion": True})
    a = _save_run(tmp_path / "moving", moving, 0)
    key = "motion_descriptor.mlp.layers.1.weight"  # the descriptor's last layer, zero-initialised
    with torch.no_grad():
        a[key].fill_(0.5)
    torch.save({"model": a, "config": moving.to_dict(), "epoch": 1}, tmp_path / "moving" / "model.pt")
    b = _save_run(tmp_path / "plain", cfg, 1)
    assert key not in b

    with pytest.raises(SystemExit, match="--missing-as-zero"):
        average_weights.main(["--runs", str(tmp_path / "moving"), str(tmp_path / "plain"), "--out",
                              str(tmp_path / "s1")])
    with pytest.raises(SystemExit, match="lacks"):  # the run with the extra tensor must come first
        average_weights.main(["--runs", str(tmp_path / "plain"), str(tmp_path / "moving"), "--out",
                              str(tmp_path / "s2"), "--missing-as-zero"])
    capsys.readouterr()
    out = average_weights.main(["--runs", str(tmp_path / "moving"), str(tmp_path / "plain"), "--out",
                                str(tmp_path / "s3"), "--missing-as-zero"])
    notes = capsys.readouterr().out.splitlines()
    assert [n for n in notes if n.startswith("note:")] == [  # the architecture's difference is named
        f"note: {tmp_path / 'plain'} differs from {tmp_path / 'moving'} in heads.refer_motion "
        "(there False, here True)"]
    model, soup_cfg = load_trained(out)
    assert soup_cfg.heads.refer_motion
    torch.testing.assert_close(model.state_dict()[key], torch.full_like(a[key], 0.25))


def test_runs_of_another_shape_are_refused():
    small = {"w": torch.ones(2, 3)}
    with pytest.raises(ValueError, match="shape"):
        average_weights.average_states([small, {"w": torch.ones(3, 3)}])
    with pytest.raises(ValueError, match="no weights"):
        average_weights.average_states([])
