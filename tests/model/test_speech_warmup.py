import csv

import numpy as np
import pytest
import torch

from echotrack.config import load_config
from model.network.echotrack import build_echotrack
from model.training import speech_aux
from model.training import train as train_mod
from model.training.speech_warmup import (
    BagOfWordsHead,
    vocabulary,
    warmup_speech_encoder,
    word_pos_weight,
    word_targets,
    words,
    words_loss,
)
from model.training.train import TrainOptions, train


def test_vocabulary_and_word_targets():
    sentences = ["The red cars, turning left.", "red BUS"]
    assert words(sentences[0]) == ["the", "red", "cars", "turning", "left"]
    vocab = vocabulary(sentences)
    assert vocab == ["bus", "cars", "left", "red", "the", "turning"]
    targets = word_targets(sentences, vocab)
    assert targets.tolist() == [[0, 1, 1, 1, 1, 1], [1, 0, 0, 1, 0, 0]]


def test_balanced_words_weigh_a_rare_word_by_its_rarity():
    sentences = ["the red car", "the car", "the car", "the car", "the car"]
    vocab = vocabulary(sentences + ["the bus"])  # "bus" occurs in none of the training transcripts
    targets = word_targets(sentences, vocab)
    weight = dict(zip(vocab, word_pos_weight(targets).tolist(), strict=True))
    assert weight == {"bus": 100.0, "car": 1.0, "red": 4.0, "the": 1.0}  # 4 negatives per positive of "red"
    head = BagOfWordsHead(2, len(vocab))
    audio = torch.randn(5, 3, 2)
    plain = words_loss(head, audio, None, targets)
    balanced = words_loss(head, audio, None, targets, word_pos_weight(targets))
    logits = head(audio, None)
    expected = torch.nn.functional.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    red = vocab.index("red")
    expected[:, red] = torch.where(targets[:, red] > 0, 4 * expected[:, red], expected[:, red])
    assert torch.allclose(balanced, expected.mean()) and not torch.allclose(balanced, plain)


def test_speech_word_balance_is_validated():
    assert load_config("tiny").train.speech_word_balance is False
    with pytest.raises(ValueError, match="speech_word_balance"):
        load_config("tiny").replace(**{"train.speech_word_balance": "yes"})


def test_warmup_learns_which_words_each_utterance_holds():
    torch.manual_seed(0)
    cfg = load_config("tiny")
    encoder = build_echotrack(cfg).query_encoder
    t = np.arange(8000) / 16000
    utterances = [(np.sin(2 * np.pi * 300 * t).astype(np.float32), "red car"),
                  (np.sign(np.sin(2 * np.pi * 40 * t)).astype(np.float32), "blue bus"),
                  (np.random.default_rng(0).standard_normal(6000).astype(np.float32), "red bus")]
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    result = warmup_speech_encoder(encoder, utterances, steps=150, lr=3e-3, batch_size=3, progress=False)
    assert result["vocabulary"] == 4
    assert result["exact_word_sets"] == 1.0
    assert result["loss"] < 0.2  # ln 2 = 0.69 at chance
    assert any(not torch.equal(before[k], v) for k, v in encoder.state_dict().items() if "hubert" in k)


def test_head_scores_the_mean_of_the_valid_tokens():
    head = BagOfWordsHead(2, 2)
    with torch.no_grad():
        head.linear.weight.copy_(torch.eye(2))
        head.linear.bias.zero_()
    audio = torch.tensor([[[1.0, 0.0], [0.0, 5.0], [9.0, 9.0]]])  # the third token is padding
    assert head(audio, torch.tensor([[False, False, True]])).tolist() == [[0.5, 2.5]]
    assert head(audio, None).tolist() == [[pytest.approx(10 / 3), pytest.approx(14 / 3)]]


def test_warmup_rejects_bad_inputs():
    encoder = build_echotrack(load_config("tiny")).query_encoder
    with pytest.raises(ValueError, match="no utterances"):
        warmup_speech_encoder(encoder, [], steps=1, lr=1e-3)
    with pytest.raises(ValueError, match="steps"):
        warmup_speech_encoder(encoder, [(np.zeros(4000, np.float32), "a")], steps=0, lr=1e-3)


def test_speech_settings_need_a_trainable_hubert():
    with pytest.raises(ValueError, match="train.speech_warmup_steps"):
        load_config("tiny").replace(**{"query_encoder.kind": "text", "train.speech_aux_weight": 1.0})
    with pytest.raises(ValueError, match="train.speech_warmup_steps"):
        load_config("tiny").replace(**{"query_encoder.freeze": True, "train.speech_warmup_steps": 5})
    with pytest.raises(ValueError, match="train.speech_aux_weight"):
        load_config("tiny").replace(**{"train.speech_aux_weight": -1.0})


def _speech_cfg():
    return load_config("tiny").replace(**{"train.epochs": 1, "train.speech_warmup_steps": 4,
                                          "train.speech_warmup_batch": 2, "train.speech_aux_weight": 0.5})


def test_train_runs_the_warmup_then_keeps_the_words_loss(synth_data, tmp_path):
    run = train(_speech_cfg(), TrainOptions(data_dir=synth_data, out_dir=tmp_path / "run", clips_per_epoch=3,
                                            progress=False, log_every=1))
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert rows[0]["kind"] == "speech_warmup_done"  # warm-up logs every 20 steps: 4 steps give the summary only
    assert any(r["kind"] == "speech_warmup_done" for r in rows)
    steps = [r for r in rows if r["kind"] == "step"]
    assert steps and all(float(r["loss_words"]) > 0 for r in steps)
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    assert state["speech"]["vocab"] and state["speech"]["vocab"] == sorted(set(state["speech"]["vocab"]))
    assert state["speech"]["head"]["linear.weight"].shape[0] == len(state["speech"]["vocab"])


def test_speech_init_reuses_another_runs_encoder_instead_of_warming_up(synth_data, tmp_path, monkeypatch):
    source = train(_speech_cfg(), TrainOptions(data_dir=synth_data, out_dir=tmp_path / "src", clips_per_epoch=1,
                                               progress=False))
    source_state = torch.load(source / "checkpoint.pt", weights_only=False)
    loaded = {}
    real_load = train_mod.load_speech_init

    def spy(model, speech, path):
        real_load(model, speech, path)
        loaded.update({k: v.clone() for k, v in model.query_encoder.state_dict().items()})

    monkeypatch.setattr(train_mod, "load_speech_init", spy)
    monkeypatch.setattr(train_mod, "run_speech_warmup", lambda *a, **k: pytest.fail("warm-up should be skipped"))
    cfg = _speech_cfg().replace(**{"fusion.kind": "xattn", "fusion.use_frequency": False,
                                   "fusion.use_g_a2v": False, "fusion.use_g_v2a": False})
    run = train(cfg, TrainOptions(data_dir=synth_data, out_dir=tmp_path / "abl", clips_per_epoch=1, progress=False,
                                  speech_init=source))
    encoder = {k[len("query_encoder."):]: v for k, v in source_state["model"].items() if k.startswith("query_encoder.")}
    assert loaded.keys() == encoder.keys() and all(torch.equal(loaded[k], encoder[k]) for k in encoder)
    assert not any(r.startswith("speech_warmup") for r in (run / "metrics.csv").read_text().splitlines())
    with pytest.raises(FileNotFoundError, match="--speech-init"):
        train(cfg, TrainOptions(data_dir=synth_data, out_dir=tmp_path / "bad", speech_init=tmp_path / "nowhere"))


def test_parse_override():
    assert train_mod._parse_override("fusion.kind=xattn") == ("fusion.kind", "xattn")
    assert train_mod._parse_override("train.lr=0.001") == ("train.lr", 0.001)
    assert train_mod._parse_override("fusion.use_frequency=false") == ("fusion.use_frequency", False)
    with pytest.raises(SystemExit, match="FIELD=VALUE"):
        train_mod._parse_override("fusion.kind")


def test_speed_perturb_changes_length_and_keeps_the_signal():
    from model.training.speech_warmup import speed_perturb

    t = np.arange(16000) / 16000
    wave = np.sin(2 * np.pi * 200 * t).astype(np.float32)
    fast = speed_perturb(wave, 2.0)
    assert len(fast) == 8000 and fast.dtype == np.float32
    source_positions = np.arange(100) * (15999 / 7999)  # output sample k reads the input near 2k
    np.testing.assert_allclose(fast[:100], np.sin(2 * np.pi * 200 * source_positions / 16000), atol=2e-2)
    assert len(speed_perturb(wave, 0.5)) == 32000


def test_word_auc_is_one_for_a_perfect_listener_and_half_for_a_deaf_one():
    from model.training.speech_warmup import BagOfWordsHead, word_auc

    torch.manual_seed(0)
    encoder = build_echotrack(load_config("tiny")).query_encoder
    t = np.arange(8000) / 16000
    utterances = [(np.sin(2 * np.pi * 300 * t).astype(np.float32), "red car"),
                  (np.sign(np.sin(2 * np.pi * 40 * t)).astype(np.float32), "blue car")]
    vocab = vocabulary([s for _, s in utterances])
    head = BagOfWordsHead(encoder.d_model, len(vocab))
    torch.nn.init.zeros_(head.linear.weight)
    deaf = word_auc(encoder, head, vocab, utterances)
    assert deaf == {"blue": 0.5, "red": 0.5}  # "car" is in every utterance: no AUC
    warmup_speech_encoder(encoder, utterances, steps=60, lr=3e-3, head=head, vocab=vocab, batch_size=2,
                          progress=False)
    assert word_auc(encoder, head, vocab, utterances) == {"blue": 1.0, "red": 1.0}


def test_warmup_scores_the_word_sets_on_a_sample_of_a_large_set():
    """``score_utterances``: the closing exact-word-set score encodes at most that many utterances."""
    torch.manual_seed(0)
    encoder = build_echotrack(load_config("tiny")).query_encoder
    t = np.arange(4000) / 16000
    utterances = [(np.sin(2 * np.pi * f * t).astype(np.float32), "red car") for f in (200, 300, 400, 500, 600)]
    calls = []
    forward = encoder.forward
    encoder.forward = lambda *a, **k: calls.append(encoder.training) or forward(*a, **k)
    result = warmup_speech_encoder(encoder, utterances, steps=2, lr=1e-3, batch_size=1, progress=False,
                                   score_utterances=3)
    assert calls == [True, True, False, False, False]  # two training steps, three scored utterances
    assert result["exact_word_sets"] in (0.0, 1 / 3, 2 / 3, 1.0)


def test_a_word_head_of_another_vocabulary_is_refused_with_both_sizes():
    source = speech_aux.SpeechAux(16, ["blue", "cars", "red"])
    other = speech_aux.SpeechAux(16, ["blue", "red"])
    with pytest.raises(ValueError, match="vocabulary of 3 words that differs from the training split's 2"):
        other.load_state_dict(source.state_dict())
    same = speech_aux.SpeechAux(16, ["blue", "cars", "red"])
    same.load_state_dict(source.state_dict())
    assert torch.equal(same.head.linear.weight, source.head.linear.weight)


def test_speech_aux_loss_of_a_balanced_run_weighs_rare_words(synth_data, tmp_path, monkeypatch):
    built = []
    real = train_mod.SpeechAux

    def spy(*args, **kwargs):
        built.append(real(*args, **kwargs))
        return built[-1]

    monkeypatch.setattr(train_mod, "SpeechAux", spy)
    train(_speech_cfg().replace(**{"train.speech_word_balance": True}),
          TrainOptions(data_dir=synth_data, out_dir=tmp_path / "run", clips_per_epoch=1, progress=False))
    speech = built[0]
    assert speech.pos_weight is not None and speech.pos_weight.shape == (len(speech.vocab),)
    assert speech.pos_weight.max() > 1.0 and speech.pos_weight.min() >= 1.0
    audio = torch.randn(1, 4, speech.head.linear.in_features)
    sentence = "the " + speech.vocab[int(speech.pos_weight.argmax())]
    uniform = real(speech.head.linear.in_features, speech.vocab)
    uniform.head.load_state_dict(speech.head.state_dict())
    assert float(speech.loss(sentence, 1.0)(audio, None)) > float(uniform.loss(sentence, 1.0)(audio, None))
