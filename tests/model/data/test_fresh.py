"""Fresh evaluation draws (model/data/synth/fresh.py, ``echotrack synth --fresh-from``) from two tiny datasets."""

import json
import shutil
from pathlib import Path

import pytest

from echotrack.cli import main
from model.data import synth
from model.data.synth.fresh import SNR_GRID_DB, SPEED_GRID, fresh_draw, used_speech
from model.data.tts import EspeakSynthesizer

TINY = dict(num_frames=2, size_hw=(64, 96), progress=False)
USED_SPEAKERS = {"f3", "m3", "Annie"}


@pytest.fixture(scope="module")
def datasets(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("fresh")
    synth.generate(root / "a", 2, seed=1, voices=["en-US+f3", "en+m3"], speeds=[0.8, 1.0], snr_db=[None, 10.0],
                   **TINY)
    synth.generate(root / "b", 1, seed=2, voices=["en-GB-x-rp+Annie"], speeds=[1.2], snr_db=[20.0], **TINY)
    return root / "a", root / "b"


def test_used_speech_reads_split_json_and_expressions(datasets, tmp_path: Path):
    used = used_speech(datasets)
    assert used.voices == {"espeak": {"en-US+f3", "en+m3", "en-GB-x-rp+Annie"}}
    assert used.speeds == {0.8, 1.0, 1.2} and used.snr_db == {None, 10.0, 20.0} and used.seeds == {1, 2}
    # a dataset written before split.json listed the speech: what its expression files say
    old = tmp_path / "old"
    shutil.copytree(datasets[0], old)
    (old / "split.json").unlink()
    spoken = set()
    for path in (old / "expression").rglob("*.json"):
        record = json.loads(path.read_text())
        del record["tts"]
        path.write_text(json.dumps(record))
        spoken.add((record["voice"], record["speed"], record["snr_db"]))
    used = used_speech([old])
    assert used.voices == {"espeak": {v for v, _, _ in spoken}} and used.seeds == set()
    assert used.speeds == {s for _, s, _ in spoken} and used.snr_db == {n for _, _, n in spoken}
    with pytest.raises(FileNotFoundError, match="no split.json"):
        used_speech([tmp_path / "nothing"])


def test_fresh_draw_avoids_everything_used(datasets):
    draw = fresh_draw(datasets, {"espeak": 4}, 3, 3, seed=7)
    espeak = EspeakSynthesizer()
    voices = draw.voices["espeak"]
    assert draw.seed == 7 and len(voices) == 4 and set(voices) <= set(espeak.voices())
    speakers = [espeak.speaker(v) for v in voices]
    assert len(set(speakers)) == 4 and not set(speakers) & USED_SPEAKERS
    assert sorted(espeak.gender(v) for v in voices) == ["female", "female", "male", "male"]
    assert len(draw.speeds) == 3 and set(draw.speeds) <= set(SPEED_GRID) and not set(draw.speeds) & {0.8, 1.0, 1.2}
    assert len(draw.snr_db) == 3 and set(draw.snr_db) <= set(SNR_GRID_DB) and not set(draw.snr_db) & {10.0, 20.0}
    assert fresh_draw(datasets, {"espeak": 4}, 3, 3, seed=7) == draw
    assert fresh_draw(datasets, {"espeak": 4}, 3, 3, seed=8).voices != draw.voices
    assert draw.record()["used"]["seeds"] == [1, 2] and draw.record()["datasets"] == [str(d) for d in datasets]
    unseeded = fresh_draw(datasets, {"espeak": 1}, 1, 1)
    assert unseeded.seed not in (1, 2) and f"seed: {unseeded.seed}" in unseeded.describe()
    with pytest.raises(ValueError, match="--seed 2"):
        fresh_draw(datasets, {"espeak": 1}, 1, 1, seed=2)


def test_fresh_draw_says_when_a_grid_is_used_up(tmp_path: Path):
    (tmp_path / "split.json").write_text(json.dumps({"generator": {"seed": 0, "speeds": list(SPEED_GRID)}}))
    with pytest.raises(ValueError, match="speed grid"):
        fresh_draw([tmp_path], {"espeak": 1}, 1, 1, seed=1)
    (tmp_path / "split.json").write_text(json.dumps({"generator": {"seed": 0, "speeds": list(SPEED_GRID[1:])}}))
    draw = fresh_draw([tmp_path], {"espeak": 1}, 3, 1, seed=1)
    assert draw.speeds == [SPEED_GRID[0]] and draw.notes == ["speeds: only 1 unused, 3 asked for"]


def test_cli_fresh_from_prints_and_records_the_draw(datasets, tmp_path: Path, capsys):
    out = tmp_path / "fresh"
    argv = ["synth", "--out", str(out), "--videos", "1", "--frames", "2", "--size", "64x96",
            "--fresh-from", str(datasets[0]), "--fresh-from", str(datasets[1])]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    generator = json.loads((out / "split.json").read_text())["generator"]
    assert f"seed: {generator['seed']}" in printed and generator["seed"] not in (1, 2)
    for name in generator["voices"]:
        assert name in printed
    assert generator["fresh_from"]["datasets"] == [str(d) for d in datasets]
    assert len(generator["voices"]) == 4 and len(generator["speeds"]) == 3 and len(generator["snr_db"]) == 3
    for path in (out / "expression").rglob("*.json"):
        record = json.loads(path.read_text())
        assert EspeakSynthesizer().speaker(record["voice"]) not in USED_SPEAKERS
        assert record["speed"] not in (0.8, 1.0, 1.2) and record["snr_db"] not in (None, 10.0, 20.0)
    # the fresh draw's own voices are excluded from a fresh draw from it
    again = fresh_draw([out], {"espeak": 4}, 3, 3, seed=11)
    assert not set(again.voices["espeak"]) & set(generator["voices"])


@pytest.mark.skipif(shutil.which("flite") is None, reason="flite is not on PATH (apt-get install flite)")
def test_fresh_flite_voices(tmp_path: Path):
    engines = {"espeak": ["en-US"], "flite": ["slt", "awb"]}
    (tmp_path / "split.json").write_text(json.dumps({"generator": {"seed": 0, "engines": engines}}))
    draw = fresh_draw([tmp_path], {"espeak": 1, "flite": 4}, 1, 1, seed=1)
    assert draw.voices["flite"] in (["kal16", "rms"], ["kal", "rms"]) and "flite voices: only 2" in draw.notes[0]
    engines["flite"] += ["rms", "kal16"]
    (tmp_path / "split.json").write_text(json.dumps({"generator": {"seed": 0, "engines": engines}}))
    with pytest.raises(ValueError, match="every flite speaker"):
        fresh_draw([tmp_path], {"flite": 1}, 1, 1, seed=1)
