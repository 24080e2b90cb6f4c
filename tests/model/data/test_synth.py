"""Tests of the Echo-Synth generator (model/data/synth/) and its speech synthesis (model/data/tts.py)."""

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import soundfile as sf

from model.data import synth
from model.data.synth.scenes import SceneObject
from model.data.synth.sentences import Query, referred_label
from model.data.tts import SAMPLE_RATE_HZ, add_noise, synthesize, voice_gender

SMALL = dict(voices=["en-US", "en+f4"], speeds=[0.8, 1.2], snr_db=[None, 10.0], size_hw=(96, 160))


def _generate(out: Path, num_videos: int = 3, num_frames: int = 8, seed: int = 0) -> dict:
    return synth.generate(out, num_videos, num_frames, seed, progress=False, **SMALL)


def _digests(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("echo_synth")
    _generate(out)
    return out


def _labels(root: Path, video: str, frame: int) -> list[list[float]]:
    path = root / "KITTI" / "labels_with_ids" / "image_02" / video / f"{frame:06d}.txt"
    return [[float(v) for v in line.split()] for line in path.read_text().splitlines()]


def test_layout_labels_and_expressions(dataset: Path):
    split = json.loads((dataset / "split.json").read_text())
    assert split["size_hw"] == [96, 160] and split["classes"] == list(synth.CLASSES)
    assert sorted(split["train"] + split["test"]) == ["0000", "0001", "0002"] and split["test"]
    for video in split["train"] + split["test"]:
        for t in range(8):
            image = cv2.imread(str(dataset / "KITTI" / "training" / "image_02" / video / f"{t:06d}.png"))
            assert image.shape == (96, 160, 3)
            for class_id, obj_id, x, y, w, h in _labels(dataset, video, t):
                assert 0 <= class_id < len(synth.CLASSES) and obj_id >= 1
                assert 0 <= x and 0 <= y and w > 0 and h > 0 and x + w <= 1 + 1e-6 and y + h <= 1 + 1e-6
                assert w * 160 >= 4 - 1e-3 and h * 96 >= 4 - 1e-3
        expression_files = sorted((dataset / "expression" / video).glob("*.json"))
        assert expression_files
        for path in expression_files:
            record = json.loads(path.read_text())
            keys = {
                "label",
                "ignore",
                "video_name",
                "sentence",
                "voice",
                "gender",
                "speed",
                "snr_db",
                "condition",
                "length",
                "attributes",
                "tts",
            }
            assert keys <= record.keys() and record["video_name"] == video
            assert record["tts"] == {"engine": "espeak", "voice": record["voice"]}
            assert sorted(record["label"], key=int) == [str(t) for t in range(8)]
            assert any(record["label"].values())
            for frame, ids in record["label"].items():
                present = {int(row[1]) for row in _labels(dataset, video, int(frame))}
                assert set(ids) <= present
            assert record["condition"] in synth.CONDITIONS and record["length"] in ("short", "long")
            wave, rate = sf.read(dataset / "audio-expression" / video / f"{path.stem}.wav")
            assert rate == SAMPLE_RATE_HZ and wave.ndim == 1 and 0.3 < len(wave) / rate < 8


def test_seqmaps_list_each_split_exactly(dataset: Path):
    split = json.loads((dataset / "split.json").read_text())
    for name in ("train", "test"):
        lines = (dataset / f"seqmap-{name}.txt").read_text().splitlines()
        expected = {f"{v}+{p.stem}" for v in split[name] for p in (dataset / "expression" / v).glob("*.json")}
        assert lines[0] == "name" and sorted(lines[1:]) == sorted(expected)


def test_referred_sets_match_attributes(dataset: Path):
    """Re-derive each label from the attributes: a red-car query refers exactly to the red cars in view."""
    for path in (dataset / "expression").rglob("*.json"):
        record = json.loads(path.read_text())
        if record["attributes"]["class"] in synth.CLASSES and record["attributes"]["position"] is None:
            class_id = synth.CLASSES.index(record["attributes"]["class"])
            for frame, ids in record["label"].items():
                rows = _labels(dataset, record["video_name"], int(frame))
                assert all(int(r[0]) == class_id for r in rows if int(r[1]) in ids)


@pytest.mark.parametrize("num_videos", [1, 2])
def test_small_splits_have_a_test_video(tmp_path: Path, num_videos: int):
    summary = synth.generate(tmp_path, num_videos, 2, 1, progress=False, **SMALL)
    assert len(summary["test"]) == 1 and len(summary["train"]) == num_videos - 1


def test_same_seed_same_bytes_other_seed_differs(tmp_path: Path, dataset: Path):
    _generate(tmp_path / "again")
    _generate(tmp_path / "other", seed=1)
    reference = _digests(dataset)
    assert _digests(tmp_path / "again") == reference
    assert _digests(tmp_path / "other") != reference


def test_renditions_respeak_each_expression_and_keep_the_first(tmp_path: Path):
    """K renditions: K expressions per sentence with the same labels, drawn voices; the first rendition and
    everything else are the files K=1 writes; the real-data loader lists the extra sequences."""
    from model.data.datasets import list_sequences

    voices = ["en-US", "en+f4", "en-US+m3", "en-GB-x-rp+f5"]
    args = dict(num_videos=3, num_frames=8, seed=0, progress=False, **(SMALL | {"voices": voices}))
    synth.generate(tmp_path / "k1", **args)
    summary = synth.generate(tmp_path / "k3", renditions=3, **args)
    one, three = _digests(tmp_path / "k1"), _digests(tmp_path / "k3")
    assert summary["expressions"] == 3 * sum(1 for k in one if k.startswith("expression/"))
    for path, digest in one.items():
        if not path.startswith(("seqmap", "split.json")):
            assert three[path] == digest, path
    first = sorted((tmp_path / "k3" / "expression").rglob("*.json"))
    extra = [p for p in first if p.stem.endswith(("-r1", "-r2"))]
    assert len(extra) == 2 * (len(first) // 3)
    drawn = set()
    for path in extra:
        base = json.loads(path.with_name(path.stem[:-3] + ".json").read_text())
        record = json.loads(path.read_text())
        assert record["label"] == base["label"] and record["sentence"] == base["sentence"]
        assert (tmp_path / "k3" / "audio-expression" / path.parent.name / f"{path.stem}.wav").is_file()
        drawn.add(record["voice"])
    assert len(drawn) > 1
    sequences = list_sequences(tmp_path / "k3", "train") + list_sequences(tmp_path / "k3", "test")
    assert len(sequences) == summary["expressions"]
    assert json.loads((tmp_path / "k3" / "split.json").read_text())["generator"]["renditions"] == 3
    with pytest.raises(ValueError, match="renditions"):
        synth.generate(tmp_path / "bad", renditions=0, **args)


def test_time_varying_reference_for_a_turning_object():
    """A car that turns only during frames 3..6 is referred by "cars turning left" only on those frames."""
    frames = 10
    x_m = np.concatenate([np.zeros(4), -np.cumsum(np.full(3, 0.3)), np.full(3, -0.9)])
    motion = ["same-direction"] * 3 + ["turning-left"] * 3 + ["same-direction"] * 4
    car = SceneObject(1, "car", "red", x_m, np.linspace(10.0, 12.0, frames), motion, "rear")
    truck = SceneObject(
        2, "truck", "red", np.full(frames, 3.5), np.full(frames, 15.0), ["stopped"] * 10, "rear"
    )
    visible = [[(car, None), (truck, None)] for _ in range(frames)]
    label = referred_label(Query("car", None, None, "turning-left"), visible, frames)
    assert [t for t in range(frames) if label[str(t)]] == [3, 4, 5]
    label = referred_label(Query("vehicle", "red", "right", None), visible, frames)
    assert all(label[str(t)] == [2] for t in range(frames))


def test_generated_videos_refer_objects_only_on_some_of_their_frames(dataset: Path):
    """Some expression refers to an object on one frame and not on another frame where it is visible."""
    for path in (dataset / "expression").rglob("*.json"):
        record = json.loads(path.read_text())
        for obj_id in {i for ids in record["label"].values() for i in ids}:
            visible = [
                int(t)
                for t in record["label"]
                if obj_id in {int(r[1]) for r in _labels(dataset, record["video_name"], int(t))}
            ]
            if any(obj_id not in record["label"][str(t)] for t in visible):
                return
    pytest.fail("no expression with a time-varying referred set")


def test_invalid_arguments_name_the_argument(tmp_path: Path):
    for kwargs, name in [
        (dict(num_videos=0), "num_videos"),
        (dict(num_frames=1), "num_frames"),
        (dict(voices=[]), "voices"),
        (dict(speeds=[2.0]), "speeds"),
        (dict(size_hw=(8, 8)), "size_hw"),
    ]:
        args = dict(out_dir=tmp_path, num_videos=1, num_frames=2, seed=0, progress=False, **SMALL) | kwargs
        with pytest.raises(ValueError, match=name):
            synth.generate(**args)


def test_cli_arguments_run(tmp_path: Path, capsys):
    from echotrack.cli import main

    argv = ["synth", "--out", str(tmp_path), "--videos", "1", "--frames", "2", "--voices", "en-US",
            "--snr-db", "none", "--size", "64x96"]
    assert main(argv) == 0
    assert "1 videos" in capsys.readouterr().out
    assert json.loads((tmp_path / "split.json").read_text())["size_hw"] == [64, 96]
    attributes = tmp_path / synth.ATTRIBUTES_TEMPLATE.format(video="0000")
    written = attributes.read_bytes()
    attributes.unlink()
    assert main(["synth", "--out", str(tmp_path), "--attributes-only"]) == 0
    assert "object attributes of 1 videos" in capsys.readouterr().out and attributes.read_bytes() == written


# ----------------------------------------------------------------------------- speech


def test_synthesize_plausible_speech():
    wave = synthesize("red cars on the left")
    assert wave.dtype == np.float32 and wave.ndim == 1
    assert 0.5 < len(wave) / SAMPLE_RATE_HZ < 4.0
    assert np.sqrt(np.mean(wave**2)) > 0.01 and np.abs(wave).max() <= 1.0
    assert np.array_equal(wave, synthesize("red cars on the left"))  # reproducible within a process


def test_speed_and_gender_change_the_audio():
    assert len(synthesize("red cars on the left", speed=1.5)) < len(
        synthesize("red cars on the left", speed=0.6)
    )
    female, male = synthesize("red cars", "en-US+f3"), synthesize("red cars", "en-US+m3")
    assert len(female) != len(male) or not np.allclose(female, male)
    assert voice_gender("en-US+f3") == "female" and voice_gender("en-GB-x-rp+m3") == "male"
    assert voice_gender("en-US") == "male"
    # named variants: the variant file's gender line
    assert voice_gender("en-US+Annie") == "female" and voice_gender("en+Andy") == "male"
    assert voice_gender("en+linda") == "female" and voice_gender("en-GB-x-rp+travis") == "male"


def test_unknown_voice_is_named():
    with pytest.raises(ValueError, match="xx-nowhere"):
        synthesize("hello", "xx-nowhere")


@pytest.mark.parametrize("kind", ["pink", "white", "road"])
@pytest.mark.parametrize("snr_db", [0.0, 10.0, 25.0])
def test_add_noise_reaches_the_requested_snr(kind: str, snr_db: float):
    rng = np.random.default_rng(0)
    clean = np.sin(np.linspace(0, 400 * np.pi, 16000)).astype(np.float32) * 0.3
    noisy = add_noise(clean, snr_db, rng, kind=kind)
    noise = noisy.astype(np.float64) - clean
    measured = 10 * np.log10(np.mean(clean.astype(np.float64) ** 2) / np.mean(noise**2))
    assert abs(measured - snr_db) < 0.1
    assert np.array_equal(add_noise(clean, None, rng), clean)


def _every_query():
    """Every query of every attribute combination."""
    for noun in (*synth.CLASSES, "vehicle"):
        for colour in (None, *synth.COLOURS):
            for position in (None, *synth.POSITIONS):
                for motion in (None, *synth.MOTIONS):
                    yield Query(noun, colour, position, motion)


def test_sentence_attributes_read_back_what_built_the_sentence():
    """Every query of every attribute combination, at both lengths: the attributes found are those it names."""
    for q in _every_query():
        named = {k for k, v in (("colour", q.colour), ("position", q.position), ("motion", q.motion)) if v}
        for length in ("short", "long"):
            assert synth.sentence_attributes(q.sentence(length)) == named, q.sentence(length)


def test_sentence_motion_reads_back_the_movement_of_the_sentence():
    """Every query, at both lengths: the movement found is the one it names (turning left or right: "turning")."""
    for q in _every_query():
        expected = "none" if q.motion is None else "turning" if q.motion.startswith("turning") else q.motion
        for length in ("short", "long"):
            assert synth.sentence_motion(q.sentence(length)) == expected, q.sentence(length)
    assert synth.sentence_motion("the cars that are not moving") == "none"


def test_attribute_files_agree_with_labels_and_are_redrawn_exactly(dataset: Path, tmp_path: Path):
    """Each object's colour and per-frame motion: what the expressions that name them refer to; and
    ``write_attribute_files`` (for datasets written before the files existed) reproduces them byte for byte."""
    attributes = {}
    for video in ("0000", "0001", "0002"):
        path = dataset / synth.ATTRIBUTES_TEMPLATE.format(video=video)
        attributes[video] = json.loads(path.read_text())
        ids = {int(r[1]) for f in range(8) for r in _labels(dataset, video, f)}
        assert ids <= {int(k) for k in attributes[video]["colour"]}  # every labelled object has attributes
        assert all(len(m) == 8 for k in ("motion", "position") for m in attributes[video][k].values())
    checked = 0
    for path in (dataset / "expression").rglob("*.json"):
        record = json.loads(path.read_text())
        record_attrs, video = record["attributes"], record["video_name"]
        for frame, ids in record["label"].items():
            for obj in map(str, ids):
                if record_attrs["colour"] is not None:
                    assert attributes[video]["colour"][obj] == record_attrs["colour"]
                    checked += 1
                for key in ("motion", "position"):
                    if record_attrs[key] is not None:
                        assert attributes[video][key][obj][int(frame)] == record_attrs[key]
                        checked += 1
    assert checked > 0
    copy = tmp_path / "copy"
    _generate(copy)
    written = {p: p.read_bytes() for p in (copy / "KITTI" / "attributes").rglob("*.json")}
    for p in written:
        p.unlink()
    assert synth.write_attribute_files(copy, progress=False) == 3
    assert {p: p.read_bytes() for p in (copy / "KITTI" / "attributes").rglob("*.json")} == written


def test_attributes_only_needs_an_echo_synth_dataset(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="split.json"):
        synth.write_attribute_files(tmp_path)


def test_failed_attributes_names_what_an_object_lacks():
    f = synth.failed_attributes
    assert f("car", None, None, None, "car", "red", "left", "oncoming") == ()
    assert f("vehicle", "red", "right", None, "truck", "red", "left", "stopped") == ("position",)
    assert f("vehicle", None, None, None, "cyclist", "red", "left", "stopped") == ("class",)
    assert f("bus", "blue", None, "turning-left", "car", "red", "ahead", "same-direction") == (
        "class", "colour", "motion")
    assert Query("car", "red", None, None).matches("car", "red", "left", "oncoming")
    assert not Query("car", "red", None, None).matches("car", "blue", "left", "oncoming")
