"""The speech engines behind ``model.data.tts.Synthesizer``: espeak-ng and flite, and Echo-Synth datasets that
use both. The flite tests need the ``flite`` command (``apt-get install flite``); its error message is tested
everywhere."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from echotrack.cli import main
from model.data import synth
from model.data.tts import (
    SAMPLE_RATE_HZ,
    SYNTHESIZERS,
    EspeakSynthesizer,
    FliteSynthesizer,
    Synthesizer,
    SynthesizerUnavailableError,
    get_synthesizer,
    synthesize,
)

needs_flite = pytest.mark.skipif(shutil.which("flite") is None,
                                 reason="flite is not on PATH (apt-get install flite): flite engine not tested")
SENTENCE = "red cars on the left"


def test_registry_names_every_engine():
    assert set(SYNTHESIZERS) == {"espeak", "flite"}
    assert all(isinstance(s, Synthesizer) and s.name == name for name, s in SYNTHESIZERS.items())
    with pytest.raises(ValueError, match="'nowhere'.*espeak, flite"):
        get_synthesizer("nowhere")


def test_espeak_engine_is_the_espeak_synthesis():
    engine = EspeakSynthesizer()
    wave, rate = engine.speak(SENTENCE, "en-US+f3", 1.2)
    assert rate == SAMPLE_RATE_HZ and np.array_equal(wave, synthesize(SENTENCE, "en-US+f3", 1.2))
    with pytest.raises(ValueError, match="pitch"):
        engine.speak(SENTENCE, "en-US", pitch=180.0)
    voices = engine.voices()
    assert {"en-US", "en+f4", "en-GB-x-rp+Annie", "en-US-nyc+m3"} <= set(voices)
    assert not any(v.startswith("en-Shaw") for v in voices)
    assert engine.speaker("en-GB-x-rp+m3") == engine.speaker("en+m3") == "m3" and engine.speaker("en-US") == ""
    assert engine.gender("en+Annie") == "female"


def test_missing_flite_fails_at_once_saying_how_to_install(tmp_path: Path, monkeypatch, capsys):
    """Without flite on PATH: the engine, generation and the command fail before writing anything, saying
    ``apt-get install flite``; espeak-only generation does not need flite."""
    monkeypatch.setenv("PATH", str(tmp_path / "no-such-folder"))
    with pytest.raises(SynthesizerUnavailableError, match="apt-get install flite"):
        FliteSynthesizer().check()
    with pytest.raises(SynthesizerUnavailableError, match="apt-get install flite"):
        FliteSynthesizer().speak(SENTENCE, "slt")
    small = dict(num_videos=1, num_frames=2, seed=0, speeds=[1.0], snr_db=[None], size_hw=(64, 96), progress=False)
    with pytest.raises(SynthesizerUnavailableError, match="apt-get install flite"):
        synth.generate(tmp_path / "both", voices={"espeak": ["en-US"], "flite": ["slt"]}, **small)
    assert not (tmp_path / "both").exists()
    argv = ["synth", "--out", str(tmp_path / "cli"), "--videos", "1", "--frames", "2", "--size", "64x96",
            "--engines", "espeak,flite"]
    assert main(argv) == 2
    assert "apt-get install flite" in capsys.readouterr().err and not (tmp_path / "cli").exists()
    assert synth.generate(tmp_path / "espeak", voices=["en-US"], **small)["expressions"] > 0


def test_unknown_engine_is_named(tmp_path: Path, capsys):
    argv = ["synth", "--out", str(tmp_path), "--videos", "1", "--frames", "2", "--engines", "espeak,festival"]
    assert main(argv) == 2 and "'festival'" in capsys.readouterr().err


@needs_flite
def test_flite_speaks_plausibly_and_reproducibly():
    engine = FliteSynthesizer()
    assert {"slt", "awb", "rms", "kal16"} <= set(engine.voices()) and "awb_time" not in engine.voices()
    wave, rate = engine.speak(SENTENCE, "slt")
    assert rate == SAMPLE_RATE_HZ and wave.dtype == np.float32 and wave.ndim == 1
    assert 0.6 < len(wave) / rate < 4.0 and np.sqrt(np.mean(wave**2)) > 0.01 and np.abs(wave).max() <= 1.0
    assert np.array_equal(wave, engine.speak(SENTENCE, "slt")[0])
    assert len(engine.speak(SENTENCE, "slt", 1.4)[0]) < 0.8 * len(engine.speak(SENTENCE, "slt", 0.7)[0])
    low, high = (engine.speak(SENTENCE, "slt", pitch=p)[0] for p in engine.pitches("slt")[::4])
    assert len(low) != len(high) or not np.allclose(low, high)
    assert engine.pitches("rms") == () and len(engine.pitches("awb")) == 5
    assert engine.gender("slt") == "female" and engine.gender("awb") == "male"
    assert engine.speaker("kal16") == engine.speaker("kal")
    if "kal" in engine.voices():  # 8 kHz voice, resampled
        narrow, wide = engine.speak(SENTENCE, "kal")[0], engine.speak(SENTENCE, "kal16")[0]
        assert abs(len(narrow) - len(wide)) < 0.05 * len(wide)
    with pytest.raises(ValueError, match="'nowhere'"):
        engine.speak(SENTENCE, "nowhere")


@needs_flite
def test_generation_with_both_engines(tmp_path: Path):
    """Every expression records its engine and voice (flite: its drawn mean F0); both engines speak; the same
    arguments give the same bytes; ``split.json`` lists each engine's voices."""
    args = dict(num_videos=2, num_frames=4, seed=2, speeds=[0.8, 1.2], snr_db=[None], size_hw=(64, 96),
                progress=False, voices={"espeak": ["en-US", "en+f4"], "flite": ["slt", "awb"]})
    synth.generate(tmp_path / "a", **args)
    synth.generate(tmp_path / "b", **args)
    engines = set()
    for path in sorted((tmp_path / "a" / "expression").rglob("*.json")):
        record = json.loads(path.read_text())
        tts = record["tts"]
        engines.add(tts["engine"])
        assert tts["voice"] == record["voice"] in args["voices"][tts["engine"]]
        assert record["gender"] == get_synthesizer(tts["engine"]).gender(tts["voice"])
        if tts["engine"] == "flite":
            assert tts["f0_mean_hz"] in FliteSynthesizer().pitches(tts["voice"])
        wave, rate = sf.read(tmp_path / "a" / "audio-expression" / path.parent.name / f"{path.stem}.wav")
        assert rate == SAMPLE_RATE_HZ and 0.3 < len(wave) / rate < 8 and np.sqrt(np.mean(wave**2)) > 0.01
        assert (tmp_path / "b" / path.relative_to(tmp_path / "a")).read_bytes() == path.read_bytes()
    assert engines == {"espeak", "flite"}
    for wav in (tmp_path / "a" / "audio-expression").rglob("*.wav"):
        assert (tmp_path / "b" / wav.relative_to(tmp_path / "a")).read_bytes() == wav.read_bytes()
    generator = json.loads((tmp_path / "a" / "split.json").read_text())["generator"]
    assert generator["engines"] == args["voices"] and generator["voices"] == ["en-US", "en+f4"]
