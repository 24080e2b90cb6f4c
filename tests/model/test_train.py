import csv
import os
import socket
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from echotrack.config import load_config
from model.training import checkpoint, loop, warm_start
from model.training import train as train_mod
from model.training.train import TrainOptions, load_trained, train


def _cfg():
    return load_config("tiny").replace(**{"train.epochs": 2, "train.lr_drop_epoch": 1,
                                          "train.track_fp_prob": 0.5, "train.track_drop_prob": 0.3})


def _weights(run: Path) -> dict:
    return torch.load(run / "model.pt", weights_only=False)["model"]


def _epoch_row(run: Path, epoch: int) -> dict:
    with (run / "metrics.csv").open() as f:
        return next(r for r in csv.DictReader(f) if r["kind"] == "epoch" and r["epoch"] == str(epoch))


def test_resume_after_interrupt_continues_exactly(synth_data, tmp_path, monkeypatch):
    opts = dict(data_dir=synth_data, epochs=2, clips_per_epoch=4, progress=False, log_every=1)
    straight = train(_cfg(), TrainOptions(out_dir=tmp_path / "straight", **opts))

    real_step, calls = loop.train_step, {"n": 0}

    def interrupting_step(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 6:  # second epoch, second clip
            raise KeyboardInterrupt
        return real_step(*args, **kwargs)

    monkeypatch.setattr(loop, "train_step", interrupting_step)
    with pytest.raises(SystemExit):
        train(_cfg(), TrainOptions(out_dir=tmp_path / "resumed", **opts))
    state = torch.load(tmp_path / "resumed" / "checkpoint.pt", weights_only=False)
    assert (state["epoch"], state["step_in_epoch"]) == (1, 1)
    monkeypatch.setattr(loop, "train_step", real_step)
    with pytest.raises(ValueError, match="--resume"):
        train(_cfg(), TrainOptions(out_dir=tmp_path / "resumed", **opts))
    with pytest.raises(ValueError, match="--clips-per-epoch 3"):  # the checkpoint keeps the epoch size
        train(None, TrainOptions(out_dir=tmp_path / "resumed", resume=True, **{**opts, "clips_per_epoch": 3}))
    without_size = {k: v for k, v in opts.items() if k != "clips_per_epoch"}  # --resume alone continues exactly
    resumed = train(None, TrainOptions(out_dir=tmp_path / "resumed", resume=True, **without_size))

    a, b = _weights(straight), _weights(resumed)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (straight / "config.json").read_text() == (resumed / "config.json").read_text()
    rows = (resumed / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("kind,epoch,step,lr") and any(r.startswith("epoch,2,") for r in rows)
    # the interrupted epoch's row covers the whole epoch: its mean loss counts the clip done before the
    # interrupt (carried in the checkpoint), so it equals the uninterrupted run's
    assert float(_epoch_row(resumed, 2)["loss"]) == pytest.approx(float(_epoch_row(straight, 2)["loss"]), rel=1e-6)
    assert float(_epoch_row(resumed, 2)["seconds"]) > 0
    model, cfg = load_trained(resumed)
    assert cfg == _cfg() and not model.training


def test_resume_without_checkpoint_is_a_clear_error(tmp_path, synth_data):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train(None, TrainOptions(data_dir=synth_data, out_dir=tmp_path / "none", resume=True))


def test_a_run_without_final_weights_is_a_clear_error_that_points_at_its_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no trained weights at .*model\.pt$"):
        checkpoint.weights_file(tmp_path)
    (tmp_path / "checkpoint.pt").write_bytes(b"")  # e.g. a speech stage's run directory: no model.pt yet
    with pytest.raises(FileNotFoundError, match=r"model\.pt \(the run has a checkpoint: pass .*checkpoint\.pt"):
        checkpoint.weights_file(tmp_path)
    assert checkpoint.weights_file(tmp_path / "checkpoint.pt") == tmp_path / "checkpoint.pt"


def test_data_parallel_with_torchrun_two_processes(synth_data, tmp_path):
    cfg_path = tmp_path / "tiny.json"
    _cfg().to_json(cfg_path)
    out = tmp_path / "ddp"
    with socket.socket() as sock:  # a free loopback port for the rendezvous
        sock.bind(("127.0.0.1", 0))
        port = str(sock.getsockname()[1])
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", port,
           "-m", "echotrack.cli", "train", "--config", str(cfg_path), "--data", str(synth_data),
           "--out", str(out), "--epochs", "1", "--clips-per-epoch", "4", "--threads", "1", "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    state = torch.load(out / "checkpoint.pt", weights_only=False)
    assert state["world_size"] == 2 and state["global_step"] == 2  # 4 clips split over 2 ranks
    assert (out / "model.pt").exists()


def test_init_from_loads_matching_weights_and_keeps_skipped_prefixes_fresh(synth_data, tmp_path, monkeypatch):
    opts = dict(data_dir=synth_data, epochs=1, clips_per_epoch=1, progress=False)
    source = train(_cfg(), TrainOptions(out_dir=tmp_path / "src", **opts))
    trained = _weights(source)
    seen = {}
    real_load = train_mod.load_init

    def spy(model, speech, path, skip, verbose, **kwargs):
        fresh = {k: v.clone() for k, v in model.state_dict().items()}
        real_load(model, speech, path, skip, verbose, **kwargs)
        seen.update(fresh=fresh, after={k: v.clone() for k, v in model.state_dict().items()})

    monkeypatch.setattr(train_mod, "load_init", spy)
    cfg = _cfg().replace(**{"heads.refer_head": "linear"})  # refer_embed no longer fits: stays fresh anyway
    train(cfg, TrainOptions(out_dir=tmp_path / "ft", init_from=source, init_skip=("fusion.",), **opts))
    fresh, after = seen["fresh"], seen["after"]
    for key, value in after.items():
        if key.startswith(("fusion.", "refer_embed.")):
            assert torch.equal(value, fresh[key]), key
        else:
            assert torch.equal(value, trained[key]), key
    with pytest.raises(FileNotFoundError, match="--init-from"):
        train(cfg, TrainOptions(out_dir=tmp_path / "bad", init_from=tmp_path / "nowhere", **opts))


def test_init_from_warns_when_the_source_has_another_architecture(synth_data, tmp_path):
    """Continuing the bundle without its ``--set query_encoder.frontend=logmel`` must not pass silently."""
    opts = dict(data_dir=synth_data, epochs=1, clips_per_epoch=1, progress=False)
    source = train(_cfg(), TrainOptions(out_dir=tmp_path / "src", **opts))
    with pytest.warns(UserWarning, match=r"query_encoder\.frontend \(there 'conv', here 'logmel'\)"):
        train(_cfg().replace(**{"query_encoder.frontend": "logmel", "query_encoder.n_mels": 4}),
              TrainOptions(out_dir=tmp_path / "logmel", init_from=source, **opts))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # the same architecture: no warning
        train(_cfg().replace(**{"train.lr": 1e-5, "train.seed": 43}),
              TrainOptions(out_dir=tmp_path / "same", init_from=source, **opts))
    differences = warm_start.architecture_differences
    assert differences({"heads": {"refer_head": "actl", "prior_prob": 0.01}},
                       {"heads": {"refer_head": "linear", "prior_prob": 0.1}}) == [
        "heads.refer_head (there 'actl', here 'linear')"]
    # a field the source's config predates counts as its default
    assert differences({"heads": {}}, {"heads": {"refer_motion": False}}) == []
    assert differences({"heads": {}}, {"heads": {"refer_motion": True}}) == [
        "heads.refer_motion (there False, here True)"]
    # so does a retired field that a source's config still holds (the bundled model.pt's), at its old value
    old = {"transformer": {"fine_level": False}, "heads": {"refer_box_grid": 0, "refer_box_source": "fused"}}
    assert differences(old, {"heads": {}}) == []
    assert differences({"transformer": {"fine_level": True}}, {}) == [
        "transformer.fine_level (there True, here False)"]


def test_init_from_warns_when_the_run_would_replay_the_source_clips(synth_data, tmp_path):
    """The epoch order depends on the seed, the epoch and the epoch size only: fine-tuning the bundle with its
    own seed and epoch size on its data sees the very clips it was trained on, in the same order."""
    opts = dict(data_dir=synth_data, epochs=1, progress=False)
    source = train(_cfg(), TrainOptions(out_dir=tmp_path / "src", clips_per_epoch=2, **opts))
    with pytest.warns(UserWarning, match=r"same train\.seed \(42\) and epoch size.*--set train\.seed=N"):
        train(_cfg(), TrainOptions(out_dir=tmp_path / "again", init_from=source, clips_per_epoch=2, **opts))
    for other, clips in (({"train.seed": 7}, 2), ({}, 3)):  # another seed, or another epoch size: new orders
        with warnings.catch_warnings():
            warnings.simplefilter("error", UserWarning)
            train(_cfg().replace(**other), TrainOptions(out_dir=tmp_path / f"other{clips}", init_from=source,
                                                        clips_per_epoch=clips, **opts))
    assert loop.epoch_order(40, 0, 42, 2) != loop.epoch_order(40, 0, 7, 2)
    bundle_like = {"config": _cfg().to_dict()}  # a model.pt: no epoch size recorded
    assert warm_start.replays_source_clips(bundle_like, _cfg(), 750)
    assert not warm_start.replays_source_clips(bundle_like, _cfg().replace(**{"train.seed": 43}), 750)
