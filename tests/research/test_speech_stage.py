"""research/speech_stage.py: a second speech stage trains only the audio encoder and its word head, in place."""

import csv
import json
import sys

import pytest
import torch

import compare_speech_frontends
import model.training.train as train_mod
import speech_stage
from echotrack.config import EchoTrackConfig, load_config
from model.training.train import TrainOptions, train


def test_stage_updates_the_encoder_and_head_only_and_records_a_balance_change(synth_data, tmp_path, monkeypatch):
    cfg = load_config("tiny").replace(**{"train.epochs": 1, "train.speech_warmup_steps": 2,
                                         "train.speech_warmup_batch": 2, "train.speech_aux_weight": 0.5})
    run = train(cfg, TrainOptions(data_dir=synth_data, out_dir=tmp_path / "run", clips_per_epoch=1, progress=False))
    before = torch.load(run / "checkpoint.pt", weights_only=False)
    monkeypatch.setattr(sys, "argv", ["speech_stage.py", "--run", str(run), "--data", str(synth_data), "--steps", "3",
                                      "--eval-data", str(synth_data), "--balance-words"])
    speech_stage.main()
    # --weights: score a trained model's word head only
    monkeypatch.setattr(sys, "argv", ["compare_speech_frontends.py", "--weights", str(run / "checkpoint.pt"),
                                      "--eval-data", str(synth_data)])
    compare_speech_frontends.main()

    after = torch.load(run / "checkpoint.pt", weights_only=False)
    changed = {k for k, v in before["model"].items() if not torch.equal(v, after["model"][k])}
    assert changed and all(k.startswith("query_encoder.") for k in changed)
    assert not torch.equal(before["speech"]["head"]["linear.weight"], after["speech"]["head"]["linear.weight"])
    assert after["global_step"] == before["global_step"] and after["epoch"] == before["epoch"]
    written = json.loads((run / "config.json").read_text())["train"]
    assert written["speech_word_balance"] is True
    stages = json.loads((run / "speech_stages.json").read_text())
    assert len(stages) == 1 and stages[0]["steps"] == 3 and stages[0]["balance_words"]
    assert 0.0 <= stages[0]["auc_after"] <= 1.0
    assert list(csv.DictReader((run / "metrics.csv").open()))[-1]["kind"] == "speech_warmup_done"


def test_compare_speech_frontends_trains_each_front_end_and_reports_word_aucs(synth_data, tmp_path, monkeypatch):
    out = tmp_path / "frontends.json"
    monkeypatch.setattr(sys, "argv", [
        "compare_speech_frontends.py", "--config", "tiny", "--data", str(synth_data), "--eval-data", str(synth_data),
        "--steps", "2", "--set", "train.speech_warmup_batch=2", "--set", "query_encoder.conv_kernel=[64, 8]",
        "--set", "query_encoder.conv_stride=[32, 4]", "--set", "query_encoder.n_mels=16", "--json", str(out),
        "--save", str(tmp_path / "encoders")])
    compare_speech_frontends.main()
    report = json.loads(out.read_text())
    assert report["steps"] == 2 and set(report) >= {"logmel", "conv"}
    for frontend in ("logmel", "conv"):
        assert 0.0 <= report[frontend]["content_word_auc"] <= 1.0 and report[frontend]["words"]
        assert "the" not in report[frontend]["words"]  # function words are left out

    # A saved encoder goes into a trained tracker: --init-from gives the rest, --speech-init the encoder.
    saved = torch.load(tmp_path / "encoders" / "logmel.pt", weights_only=False)
    assert saved["config"]["query_encoder"]["frontend"] == "logmel"
    cfg = EchoTrackConfig.from_dict(saved["config"]).replace(**{"train.epochs": 1, "train.speech_aux_weight": 0.5})
    tracker = train(cfg.replace(**{"query_encoder.frontend": "conv", "train.speech_warmup_steps": 1}),
                    TrainOptions(data_dir=synth_data, out_dir=tmp_path / "tracker", clips_per_epoch=1, progress=False))
    grafted = {}
    real_load = train_mod.load_speech_init

    def spy(model, speech, path):  # the weights right after loading, before the training step changes them
        real_load(model, speech, path)
        grafted.update({k: v.clone() for k, v in model.state_dict().items()})
        grafted["speech"] = speech.head.linear.weight.detach().clone()

    monkeypatch.setattr(train_mod, "load_speech_init", spy)
    train(cfg, TrainOptions(data_dir=synth_data, out_dir=tmp_path / "grafted", clips_per_epoch=1, progress=False,
                            init_from=tracker, speech_init=tmp_path / "encoders" / "logmel.pt"))
    source = torch.load(tracker / "checkpoint.pt", weights_only=False)["model"]
    for name, value in grafted.items():
        if name == "speech":
            assert torch.equal(value, saved["speech"]["head"]["linear.weight"])
        elif name.startswith("query_encoder."):
            assert torch.equal(value, saved["model"][name]), name
        else:
            assert torch.equal(value, source[name]), name


def test_stage_can_start_a_new_run_from_trained_weights_which_train_then_continues(synth_data, tmp_path, monkeypatch):
    cfg = load_config("tiny").replace(**{"train.epochs": 1, "train.speech_warmup_steps": 2,
                                         "train.speech_warmup_batch": 2, "train.speech_aux_weight": 0.5})
    source = train(cfg, TrainOptions(data_dir=synth_data, out_dir=tmp_path / "src", clips_per_epoch=1, progress=False))
    weights = torch.load(source / "checkpoint.pt", weights_only=False)
    monkeypatch.setattr(sys, "argv", ["speech_stage.py", "--run", str(tmp_path / "x"), "--from",
                                      str(source / "model.pt"), "--data", str(synth_data), "--steps", "2"])
    with pytest.raises(SystemExit, match="no speech word head"):  # a run's model.pt has no word head
        speech_stage.main()
    stage = tmp_path / "stage"
    argv = ["speech_stage.py", "--run", str(stage), "--from", str(source), "--data", str(synth_data),
            "--steps", "2", "--balance-words"]
    monkeypatch.setattr(sys, "argv", argv)
    speech_stage.main()
    state = torch.load(stage / "checkpoint.pt", weights_only=False)
    assert state["global_step"] == 0 and state["step_in_epoch"] == 0
    assert all(v.dtype == torch.float32 for v in state["model"].values() if v.is_floating_point())
    changed = {k for k, v in weights["model"].items() if not torch.equal(v.float(), state["model"][k])}
    assert changed and all(k.startswith("query_encoder.") for k in changed)
    assert json.loads((stage / "config.json").read_text())["train"]["speech_word_balance"] is True
    with pytest.raises(SystemExit, match="already holds"):  # never overwrites a run
        speech_stage.main()
    run = train(EchoTrackConfig.from_json(stage / "config.json"),
                TrainOptions(data_dir=synth_data, out_dir=tmp_path / "tracker", clips_per_epoch=1, progress=False,
                             init_from=stage / "checkpoint.pt"))
    tracker = torch.load(run / "checkpoint.pt", weights_only=False)
    assert tracker["config"]["train"]["speech_word_balance"] is True
