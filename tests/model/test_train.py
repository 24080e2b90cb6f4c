import csv
import json
import math
import os
import socket
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from echotrack.config import load_config
from model.training import train as train_mod
from model.training.train import TrainOptions, load_trained, train


def _cfg():
    return load_config("tiny").replace(**{"train.epochs": 2, "train.lr_drop_epoch": 1,
                                          "train.track_fp_prob": 0.5, "train.track_drop_prob": 0.3,
                                          "train.audio_speed_perturb": [0.8, 1.2]})


def _weights(run: Path) -> dict:
    return torch.load(run / "model.pt", weights_only=False)["model"]


def _epoch_row(run: Path, epoch: int) -> dict:
    with (run / "metrics.csv").open() as f:
        return next(r for r in csv.DictReader(f) if r["kind"] == "epoch" and r["epoch"] == str(epoch))


def test_resume_after_interrupt_continues_exactly(synth_data, tmp_path, monkeypatch):
    opts = dict(data_dir=synth_data, epochs=2, clips_per_epoch=4, progress=False, log_every=1)
    straight = train(_cfg(), TrainOptions(out_dir=tmp_path / "straight", **opts))

    real_step, calls = train_mod.train_step, {"n": 0}

    def interrupting_step(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 6:  # second epoch, second clip
            raise KeyboardInterrupt
        return real_step(*args, **kwargs)

    monkeypatch.setattr(train_mod, "train_step", interrupting_step)
    with pytest.raises(SystemExit):
        train(_cfg(), TrainOptions(out_dir=tmp_path / "resumed", **opts))
    state = torch.load(tmp_path / "resumed" / "checkpoint.pt", weights_only=False)
    assert (state["epoch"], state["step_in_epoch"]) == (1, 1)
    monkeypatch.setattr(train_mod, "train_step", real_step)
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


@pytest.mark.parametrize("factor", [0.8, 1.25])
def test_speed_perturbation_plays_the_query_faster_or_slower(factor):
    rate, seconds = 16000, 1.0
    t = torch.arange(int(rate * seconds)) / rate
    tone = torch.sin(2 * torch.pi * 400.0 * t)
    out = train_mod.speed_perturb(tone, rate, factor, factor, torch.Generator().manual_seed(0))
    assert out.shape == (math.ceil(len(tone) / factor),)
    spectrum = torch.fft.rfft(out[1000:-1000] * torch.hann_window(len(out) - 2000))
    peak_hz = float(spectrum.abs().argmax()) * rate / (len(out) - 2000)
    assert peak_hz == pytest.approx(400.0 * factor, abs=3.0)  # a tape played faster: higher and shorter


def test_speed_perturbation_draws_from_the_grid_and_keeps_unit_speed():
    g = torch.Generator().manual_seed(0)
    wave = torch.randn(8000)
    lengths = {len(train_mod.speed_perturb(wave, 16000, 0.9, 1.1, g)) for _ in range(60)}
    assert lengths == {math.ceil(8000 / r) for r in (0.9, 0.95, 1.0, 1.05, 1.1)}
    assert train_mod.speed_perturb(wave, 16000, 1.0, 1.0, g) is wave


@pytest.mark.parametrize("bad", [[1.2, 0.8], [0.3, 1.0], [1.0], "fast"])
def test_speed_perturbation_range_is_validated(bad):
    with pytest.raises(ValueError, match="train.audio_speed_perturb"):
        load_config("tiny").replace(**{"train.audio_speed_perturb": bad})


def test_resume_without_checkpoint_is_a_clear_error(tmp_path, synth_data):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train(None, TrainOptions(data_dir=synth_data, out_dir=tmp_path / "none", resume=True))


def test_a_run_without_final_weights_is_a_clear_error_that_points_at_its_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no trained weights at .*model\.pt$"):
        train_mod.weights_file(tmp_path)
    (tmp_path / "checkpoint.pt").write_bytes(b"")  # e.g. a speech stage's run directory: no model.pt yet
    with pytest.raises(FileNotFoundError, match=r"model\.pt \(the run has a checkpoint: pass .*checkpoint\.pt"):
        train_mod.weights_file(tmp_path)
    assert train_mod.weights_file(tmp_path / "checkpoint.pt") == tmp_path / "checkpoint.pt"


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
    real_load = train_mod._load_init

    def spy(model, speech, path, skip, verbose, **kwargs):
        fresh = {k: v.clone() for k, v in model.state_dict().items()}
        real_load(model, speech, path, skip, verbose, **kwargs)
        seen.update(fresh=fresh, after={k: v.clone() for k, v in model.state_dict().items()})

    monkeypatch.setattr(train_mod, "_load_init", spy)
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
    assert train_mod.architecture_differences({"heads": {"refer_box_grid": 0, "prior_prob": 0.01}},
                                              {"heads": {"refer_box_grid": 3, "prior_prob": 0.1}}) == [
        "heads.refer_box_grid (there 0, here 3)"]
    # a field the source's config predates counts as its default (the bundle's config has no heads.refer_motion)
    assert train_mod.architecture_differences({"heads": {}}, {"heads": {"refer_motion": False}}) == []
    assert train_mod.architecture_differences({"heads": {}}, {"heads": {"refer_motion": True}}) == [
        "heads.refer_motion (there False, here True)"]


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
    assert train_mod._epoch_order(40, 0, 42, 2) != train_mod._epoch_order(40, 0, 7, 2)
    bundle_like = {"config": _cfg().to_dict()}  # a model.pt: no epoch size recorded
    assert train_mod.replays_source_clips(bundle_like, _cfg(), 750)
    assert not train_mod.replays_source_clips(bundle_like, _cfg().replace(**{"train.seed": 43}), 750)


def test_attribute_aux_trains_its_heads_and_resumes(synth_data, tmp_path):
    """``train.attribute_aux_weight``: a logged ``loss_attr``, heads saved in the checkpoint, and the
    gradient reaches the decoder (the point: its query embeddings must carry colour and motion)."""
    cfg = _cfg().replace(**{"train.attribute_aux_weight": 0.5, "train.epochs": 1})
    run = train(cfg, TrainOptions(data_dir=synth_data, out_dir=tmp_path / "run", epochs=1, clips_per_epoch=3,
                                  progress=False))
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    assert set(state["attributes"]) == {"colour.weight", "colour.bias", "motion.weight", "motion.bias"}
    assert state["attributes"]["colour.weight"].shape[0] == 6 and state["attributes"]["motion.weight"].shape[0] == 7
    row = _epoch_row(run, 1)
    assert float(row["loss_attr"]) > 0
    resumed = train(None, TrainOptions(data_dir=synth_data, out_dir=run, epochs=2, clips_per_epoch=3,
                                       progress=False, resume=True))
    after = torch.load(resumed / "checkpoint.pt", weights_only=False)
    assert not torch.equal(after["attributes"]["colour.weight"], state["attributes"]["colour.weight"])

    from model.data.datasets import build_clip_dataset
    from model.network.echotrack import build_echotrack
    from model.training.clip import clip_loss
    from model.training.losses import build_criterion

    model, criterion = build_echotrack(cfg), build_criterion(cfg)
    item = next(it for it in (build_clip_dataset(cfg, synth_data, "train")[i] for i in range(4))
                if any(len(t["labels"]) for t in it["targets"]))
    aux = train_mod.AttributeAux(cfg.transformer.d_model)
    losses = clip_loss(model, criterion, item["images"], train_mod.query_inputs(model, item),
                       [train_mod.to_frame_targets(t) for t in item["targets"]],
                       attribute_loss=aux.loss(item["targets"], 1.0))
    model.zero_grad()
    losses["loss_attr"].backward()
    assert losses["loss_attr"] > 0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.transformer.parameters())


def test_attribute_aux_without_attribute_files_is_a_clear_error(synth_data, tmp_path):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(synth_data, data)
    shutil.rmtree(data / "KITTI" / "attributes")
    cfg = _cfg().replace(**{"train.attribute_aux_weight": 0.5})
    with pytest.raises(ValueError, match="--attributes-only"):
        train(cfg, TrainOptions(data_dir=data, out_dir=tmp_path / "run", epochs=1, clips_per_epoch=1, progress=False))


def test_trainable_prefixes_train_only_those_modules(synth_data, tmp_path):
    """``train.trainable``: from an --init-from start, the named modules change and every other weight stays
    exactly as loaded."""
    start = train(_cfg().replace(**{"train.epochs": 1}),
                  TrainOptions(data_dir=synth_data, out_dir=tmp_path / "start", epochs=1, clips_per_epoch=2,
                               progress=False))
    cfg = _cfg().replace(**{"train.epochs": 1, "train.lr": 1e-2, "train.trainable": ["refer_embed"]})
    run = train(cfg, TrainOptions(data_dir=synth_data, out_dir=tmp_path / "heads", epochs=1, clips_per_epoch=3,
                                  progress=False, init_from=start))
    before, after = _weights(start), _weights(run)
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("refer_embed.") for k in changed), sorted(changed)
    assert json.loads((run / "config.json").read_text())["train"]["trainable"] == ["refer_embed"]


def test_trainable_prefix_that_names_nothing_is_a_clear_error(synth_data, tmp_path):
    cfg = _cfg().replace(**{"train.trainable": ["refer_embd"]})
    with pytest.raises(ValueError, match=r"train.trainable: \['refer_embd'\] name no parameter.*refer_embed"):
        train(cfg, TrainOptions(data_dir=synth_data, out_dir=tmp_path / "run", epochs=1, clips_per_epoch=1,
                                progress=False))


def test_trainable_prefixes_that_leave_nothing_to_train_are_a_clear_error():
    model = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Linear(2, 1))
    model[0].requires_grad_(False)  # frozen already, as the backbone's stem is
    with pytest.raises(ValueError, match="nothing would train"):
        train_mod.restrict_training(model, ["0"])
    assert train_mod.restrict_training(model, ["1"]) == 3 and not model[0].weight.requires_grad
