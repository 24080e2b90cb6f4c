"""research/respeak.py: the same scenes and sentences, spoken by other voices."""

import json
import shutil

import numpy as np
import pytest
import soundfile as sf

import respeak


def _expressions(root):
    folder = root / "expression"
    return {p.relative_to(folder): json.loads(p.read_text()) for p in sorted(folder.glob("*/*.json"))}


def test_respeak_keeps_scenes_and_sentences_and_changes_the_voice(synth_data, tmp_path):
    out = tmp_path / "respoken"
    count = respeak.respeak(synth_data, out, "espeak", ["en-GB-x-rp+f4"], seed=1, progress=False)
    before, after = _expressions(synth_data), _expressions(out)
    assert count == len(after) == len(before) > 0
    for key, record in after.items():
        assert record["sentence"] == before[key]["sentence"] and record["label"] == before[key]["label"]
        assert record["voice"] == "en-GB-x-rp+f4" and record["tts"] == {"engine": "espeak", "voice": "en-GB-x-rp+f4"}
        old = sf.read(synth_data / "audio-expression" / key.with_suffix(".wav"))[0]
        new = sf.read(out / "audio-expression" / key.with_suffix(".wav"))[0]
        assert new.size > 0 and not (old.shape == new.shape and np.allclose(old, new))
    frames = sorted((synth_data / "KITTI").rglob("*.png"))
    assert frames and all((out / f.relative_to(synth_data)).read_bytes() == f.read_bytes() for f in frames)
    with pytest.raises(FileExistsError):
        respeak.respeak(synth_data, out, "espeak", ["en-US"], progress=False)
    with pytest.raises(ValueError, match="not voices of espeak"):
        respeak.respeak(synth_data, tmp_path / "bad", "espeak", ["no-such-voice"], progress=False)


@pytest.mark.skipif(shutil.which("flite") is None, reason="flite is not on PATH (apt-get install flite)")
def test_respeak_with_flite(synth_data, tmp_path):
    out = tmp_path / "flite"
    respeak.respeak(synth_data, out, "flite", ["slt", "awb"], seed=0, progress=False)
    assert {r["tts"]["engine"] for r in _expressions(out).values()} == {"flite"}
