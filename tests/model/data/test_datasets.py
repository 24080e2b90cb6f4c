"""Dataset layouts, label parsing (model/data/layouts.py) and training clips (model/data/datasets.py)."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import soundfile as sf
import torch

from echotrack.config import load_config
from model.data.datasets import ClipDataset, build_clip_dataset, clip_collate
from model.data.layouts import DatasetError, detect_layout, labels_to_boxes_cxcywh, list_sequences, read_labels

IMAGE_HW = (24, 40)  # original frames
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)

# video -> number of frames; each frame is filled with a colour that encodes (video, frame).
VIDEOS = {"0001": 3, "0005": 4}
# (video, expression) -> (sentence, {frame: referred ids}, metadata)
EXPRESSIONS = {
    ("0001", "red-cars"): ("red cars", {0: [1], 1: [1, 2], 2: [2]}, {"gender": "female", "snr_db": 10}),
    ("0001", "gap"): ("with a gap", {0: [1], 2: [1]}, {"gender": "male"}),
    ("0005", "left-person"): ("the person on the left", {0: [7], 1: [7], 2: [7], 3: [7]}, {"gender": "male"}),
}


def frame_colour(video: str, frame: int) -> tuple[int, int, int]:
    """RGB colour of a fixture frame."""
    return (10 * int(video[-1]), 20 + 30 * frame, 200)


def frame_labels(video: str, frame: int) -> list[list[float]]:
    """Label rows (class, id, x, y, w, h) of a fixture frame; boxes move with the frame index."""
    if video == "0001":
        return [[0, 1, 0.1 + 0.1 * frame, 0.2, 0.3, 0.4], [2, 2, 0.5, 0.5, 0.2, 0.2]]
    return [[1, 7, 0.05 * frame, 0.1, 0.2, 0.5]]


def write_echo_kitti(root: Path, audio: bool = True, audio_ext: str = ".wav") -> Path:
    """A 2-video Echo-KITTI layout: PNG frames, labels_with_ids, expression JSONs and (8 kHz) audio."""
    for video, num_frames in VIDEOS.items():
        image_dir = root / "KITTI/training/image_02" / video
        label_dir = root / "KITTI/labels_with_ids/image_02" / video
        image_dir.mkdir(parents=True)
        label_dir.mkdir(parents=True)
        for frame in range(num_frames):
            rgb = np.zeros((*IMAGE_HW, 3), np.uint8)
            rgb[:] = frame_colour(video, frame)
            cv2.imwrite(str(image_dir / f"{frame:06d}.png"), rgb[..., ::-1])
            lines = [" ".join(f"{v:g}" for v in row) for row in frame_labels(video, frame)]
            (label_dir / f"{frame:06d}.txt").write_text("\n".join(lines) + "\n")
    for (video, name), (sentence, label, metadata) in EXPRESSIONS.items():
        expr_dir = root / "expression" / video
        expr_dir.mkdir(parents=True, exist_ok=True)
        data = {
            "label": {str(k): v for k, v in label.items()},
            "ignore": [],
            "video_name": video,
            "sentence": sentence,
            **metadata,
        }
        (expr_dir / f"{name}.json").write_text(json.dumps(data))
        if audio:
            audio_dir = root / "audio-expression" / video
            audio_dir.mkdir(parents=True, exist_ok=True)
            t = np.arange(4000) / 8000
            sf.write(audio_dir / f"{name}{audio_ext}", 0.3 * np.sin(2 * np.pi * 440 * t), 8000)
    return root


@pytest.fixture
def echo_kitti(tmp_path):
    return write_echo_kitti(tmp_path / "echo-kitti")


def test_layout_and_sequences(echo_kitti):
    layout = detect_layout(echo_kitti)
    assert layout.name == "echo-kitti"
    assert layout.image_path("0001", 2) == echo_kitti / "KITTI/training/image_02/0001/000002.png"
    assert layout.label_path("0001", 2) == echo_kitti / "KITTI/labels_with_ids/image_02/0001/000002.txt"
    assert layout.num_frames("0005") == 4
    train = list_sequences(echo_kitti, "train")
    test = list_sequences(echo_kitti, "test")  # 0005 is an Echo-KITTI test video
    assert [s.seq_name for s in train] == ["0001+gap", "0001+red-cars"]
    assert [s.seq_name for s in test] == ["0005+left-person"]
    seq = train[1]
    assert seq.sentence == "red cars"
    assert seq.num_frames == 3 and seq.frame_indices == [0, 1, 2]
    assert seq.referred_ids == {0: [1], 1: [1, 2], 2: [2]}
    assert seq.metadata == {"gender": "female", "snr_db": 10}
    assert seq.audio_path == echo_kitti / "audio-expression/0001/red-cars.wav"
    with pytest.raises(DatasetError, match="unknown split 'val'"):
        list_sequences(echo_kitti, "val")


def test_seqmap_selects_sequences(echo_kitti):
    (echo_kitti / "seqmap-val.txt").write_text("name\n0005+left-person\n0001+red-cars\n")
    assert [s.seq_name for s in list_sequences(echo_kitti, "val")] == ["0005+left-person", "0001+red-cars"]
    (echo_kitti / "seqmap-bad.txt").write_text("name\n0005-left-person\n")
    with pytest.raises(DatasetError, match=r"seqmap-bad.txt, line 2"):
        list_sequences(echo_kitti, "bad")


def _brute_force_clips(sequences, clip_frames):
    clips = []
    for seq in sequences:
        for start in range(seq.num_frames):
            frames = list(range(start, start + clip_frames))
            if all(f in seq.referred_ids for f in frames):
                clips.append((seq.seq_name, frames))
    return clips


@pytest.mark.parametrize("clip_frames", [1, 2, 3])
def test_clips_never_straddle_videos(echo_kitti, clip_frames):
    (echo_kitti / "seqmap-all.txt").write_text("name\n0001+red-cars\n0001+gap\n0005+left-person\n")
    dataset = ClipDataset(echo_kitti, "all", clip_frames=clip_frames, image_hw=(16, 32), query_mode="text")
    expected = _brute_force_clips(dataset.sequences, clip_frames)
    got = []
    for item in (dataset[i] for i in range(len(dataset))):
        video, frames = item["video"], item["frames"]
        got.append((f"{video}+{item['expression']}", frames))
        assert frames == list(range(frames[0], frames[0] + clip_frames))
        assert frames[-1] < VIDEOS[video]
        for t, frame in enumerate(frames):  # every image really is that frame of that video
            pixel = item["images"][t, :, 0, 0].numpy()
            rgb = (pixel * np.array(STD) + np.array(MEAN)) * 255
            np.testing.assert_allclose(rgb, frame_colour(video, frame), atol=0.6)
    assert got == expected
    # 3 + 4 frames: a sampler over the concatenated frames would give one clip more per straddle.
    assert len(dataset) == {1: 3 + 2 + 4, 2: 2 + 0 + 3, 3: 1 + 0 + 2}[clip_frames]


def test_item_contents_audio_mode(echo_kitti):
    dataset = ClipDataset(echo_kitti, "train", clip_frames=2, image_hw=(16, 32))
    item = next(dataset[i] for i in range(len(dataset)) if dataset[i]["expression"] == "red-cars")
    assert item["images"].shape == (2, 3, 16, 32) and item["images"].dtype == torch.float32
    wave = item["waveform_16k"]
    assert wave.dtype == torch.float32 and wave.shape == (8000,)  # 0.5 s at 8 kHz, resampled
    assert "sentence" not in item
    assert item["frames"] == [0, 1]
    first, second = item["targets"]
    torch.testing.assert_close(
        first["boxes_cxcywh"], torch.tensor([[0.25, 0.4, 0.3, 0.4], [0.6, 0.6, 0.2, 0.2]])
    )
    torch.testing.assert_close(second["boxes_cxcywh"][0], torch.tensor([0.35, 0.4, 0.3, 0.4]))
    assert first["labels"].tolist() == [0, 0] and first["labels"].dtype == torch.long
    assert first["class_ids"].tolist() == [0, 2]
    assert first["obj_ids"].tolist() == [1, 2]
    assert first["referred"].tolist() == [True, False]
    assert second["referred"].tolist() == [True, True]
    assert clip_collate([item]) == [item]
    # The decoded audio is cached per file.
    assert list(dataset._audio_cache) == [echo_kitti / "audio-expression/0001/red-cars.wav"]


def test_text_mode_returns_sentence(echo_kitti):
    dataset = ClipDataset(echo_kitti, "test", clip_frames=2, image_hw=(16, 32), query_mode="text")
    item = dataset[0]
    assert item["sentence"] == "the person on the left"
    assert "waveform_16k" not in item


def test_box_conversion_clips_and_drops():
    labels = np.array(
        [
            [0, 1, 0.1, 0.2, 0.3, 0.4],  # inside
            [0, 2, 0.9, 0.5, 0.3, 0.2],  # over the right edge: clipped to x in [0.9, 1]
            [0, 3, -0.1, -0.2, 0.3, 0.4],  # over the top-left corner: [0, 0.2] x [0, 0.2]
            [0, 4, 0.5, 0.5, 0.0, 0.2],  # no width
            [0, 5, 1.2, 0.5, 0.1, 0.1],  # entirely outside
        ]
    )
    boxes, keep = labels_to_boxes_cxcywh(labels)
    assert keep.tolist() == [True, True, True, False, False]
    np.testing.assert_allclose(boxes, [[0.25, 0.4, 0.3, 0.4], [0.95, 0.6, 0.1, 0.2], [0.1, 0.1, 0.2, 0.2]])


def test_read_labels(tmp_path):
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    assert read_labels(empty).shape == (0, 6)
    good = tmp_path / "good.txt"
    good.write_text("0 3 0.1 0.2 0.3 0.4\n\n1 4 0.5 0.5 0.1 0.1\n")
    np.testing.assert_allclose(read_labels(good), [[0, 3, 0.1, 0.2, 0.3, 0.4], [1, 4, 0.5, 0.5, 0.1, 0.1]])
    with pytest.raises(DatasetError, match="label file not found: .*absent.txt"):
        read_labels(tmp_path / "absent.txt")


def test_malformed_label_names_file_and_line(echo_kitti):
    bad = echo_kitti / "KITTI/labels_with_ids/image_02/0005/000001.txt"
    bad.write_text("1 7 0.05 0.1 0.2 0.5\n1 7 0.1 oops 0.2\n")
    with pytest.raises(DatasetError, match=rf"{bad}, line 2"):
        read_labels(bad)
    dataset = ClipDataset(echo_kitti, "test", clip_frames=2, image_hw=(16, 32), query_mode="text")
    with pytest.raises(DatasetError, match="000001.txt, line 2"):
        dataset[0]


def test_missing_files_are_named(echo_kitti):
    audio = echo_kitti / "audio-expression/0005/left-person.wav"
    audio.unlink()
    with pytest.raises(DatasetError, match="audio-expression/0005/left-person.mp3"):
        ClipDataset(echo_kitti, "test", image_hw=(16, 32))
    ClipDataset(echo_kitti, "test", image_hw=(16, 32), query_mode="text")  # text mode needs no audio
    image = echo_kitti / "KITTI/training/image_02/0005/000002.png"
    image.unlink()
    dataset = ClipDataset(echo_kitti, "test", image_hw=(16, 32), query_mode="text")
    with pytest.raises(DatasetError, match="image file not found: .*0005/000002.png"):
        [dataset[i] for i in range(len(dataset))]
    (echo_kitti / "seqmap-x.txt").write_text("name\n0005+nobody\n")
    with pytest.raises(DatasetError, match="expression file not found: .*expression/0005/nobody.json"):
        list_sequences(echo_kitti, "x")
    (echo_kitti / "expression/0005/left-person.json").write_text("{not json")
    with pytest.raises(DatasetError, match="left-person.json is not valid JSON"):
        list_sequences(echo_kitti, "test")


def test_corrupt_audio_is_named(echo_kitti):
    (echo_kitti / "audio-expression/0005/left-person.wav").write_bytes(b"not audio at all" * 8)
    dataset = ClipDataset(echo_kitti, "test", image_hw=(16, 32))
    with pytest.raises(DatasetError, match="left-person.wav.*could not decode audio"):
        dataset[0]


def test_refer_kitti_is_text_only(tmp_path):
    root = write_echo_kitti(tmp_path / "refer-kitti", audio=False)
    assert detect_layout(root).name == "refer-kitti"
    assert list_sequences(root, "train")[0].audio_path is None
    with pytest.raises(DatasetError, match="query_mode='text'"):
        ClipDataset(root, "train", image_hw=(16, 32))
    assert ClipDataset(root, "train", image_hw=(16, 32), query_mode="text")[0]["sentence"]


def test_echo_bdd_layout(tmp_path):
    root = tmp_path / "echo-bdd"
    video = "b1c66a42-6f7d68ca"
    image_dir = root / "bdd100k/images/track/val" / video
    label_dir = root / "bdd100k/labels_with_ids" / video
    image_dir.mkdir(parents=True)
    label_dir.mkdir(parents=True)
    for number in (1, 2, 3):  # files are 1-based, 7 digits
        rgb = np.full((*IMAGE_HW, 3), 40 * number, np.uint8)
        cv2.imwrite(str(image_dir / f"{video}-{number:07d}.jpg"), rgb)
        (label_dir / f"{video}-{number:07d}.txt").write_text(f"0 {number} 0.1 0.1 0.2 0.2\n")
    (root / "bdd100k/expressions" / video).mkdir(parents=True)
    expression = {"label": {"0": [1], "1": [2]}, "ignore": [], "video_name": video, "sentence": "cars"}
    (root / "bdd100k/expressions" / video / "cars.json").write_text(json.dumps(expression))
    (root / "bdd100k/audio-expressions").mkdir(parents=True)
    sf.write(root / "bdd100k/audio-expressions/cars.mp3", np.zeros(4000, np.float32), 16000)

    layout = detect_layout(root)
    assert layout.name == "echo-bdd"
    assert layout.image_path(video, 0) == image_dir / f"{video}-0000001.jpg"
    assert layout.label_path(video, 2) == label_dir / f"{video}-0000003.txt"
    assert layout.audio_path(video, "cars") == root / "bdd100k/audio-expressions/cars.mp3"
    assert layout.num_frames(video) == 3
    assert layout.split_videos("val") == [video] and layout.split_videos("train") == []
    (seq,) = list_sequences(root, "val")
    assert seq.frame_indices == [0, 1] and seq.audio_path is not None
    dataset = ClipDataset(root, "val", clip_frames=2, image_hw=(16, 32))
    (item,) = [dataset[i] for i in range(len(dataset))]
    # frame index 0 is file -0000001: the label of object 1, referred in key "0"
    assert item["targets"][0]["obj_ids"].tolist() == [1] and item["targets"][0]["referred"].tolist() == [True]
    assert item["targets"][1]["obj_ids"].tolist() == [2] and item["targets"][1]["referred"].tolist() == [True]
    assert item["waveform_16k"].shape == (4000,)


def test_not_a_dataset_root(tmp_path):
    with pytest.raises(DatasetError, match="dataset root not found"):
        detect_layout(tmp_path / "nothing")
    with pytest.raises(DatasetError, match="is not a dataset root"):
        detect_layout(tmp_path)


def test_build_clip_dataset_reads_config(echo_kitti):
    cfg = load_config("tiny")
    dataset = build_clip_dataset(cfg, echo_kitti, "train")
    item = dataset[0]
    assert item["images"].shape == (cfg.train.clip_frames, 3, cfg.input.image_height, cfg.input.image_width)
    assert "waveform_16k" in item
    text_cfg = cfg.replace(**{"query_encoder.kind": "text"})
    assert "sentence" in build_clip_dataset(text_cfg, echo_kitti, "train")[0]


def test_attribute_files_give_colour_and_motion_ids(echo_kitti):
    path = echo_kitti / "KITTI/attributes/image_02/0001.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"colour": {"1": "red", "2": "white"},
                                "motion": {"1": ["stopped", "oncoming", "turning-left"]},
                                "position": {"2": ["left", "right", "ahead"]}}))
    dataset = ClipDataset(echo_kitti, "train", clip_frames=2, image_hw=(16, 32))
    items = [dataset[i] for i in range(len(dataset))]
    first, second = next(it for it in items if it["video"] == "0001" and it["frames"] == [0, 1])["targets"]
    assert first["colour_ids"].tolist() == [0, 5]  # red, white (ATTRIBUTE_COLOURS order)
    assert first["motion_ids"].tolist() == [4, -1] and second["motion_ids"].tolist() == [1, -1]  # 2 has none
    assert first["position_ids"].tolist() == [-1, 0] and second["position_ids"].tolist() == [-1, 2]
    other = ClipDataset(echo_kitti, "test", clip_frames=1, image_hw=(16, 32))[0]["targets"][0]  # 0005: no file
    assert other["colour_ids"].tolist() == other["motion_ids"].tolist() == other["position_ids"].tolist() == [-1]


@pytest.mark.parametrize("content, what", [("{not json", "not an object attribute file"),
                                           ('{"colour": {"1": "purple"}}', "unknown attribute")])
def test_malformed_attribute_file_is_named(echo_kitti, content, what):
    path = echo_kitti / "KITTI/attributes/image_02/0001.json"
    path.parent.mkdir(parents=True)
    path.write_text(content)
    dataset = ClipDataset(echo_kitti, "train", clip_frames=1, image_hw=(16, 32))
    index = next(i for i, (s, _) in enumerate(dataset.items) if dataset.sequences[s].video == "0001")
    with pytest.raises(DatasetError, match=what) as info:
        dataset[index]
    assert str(path) in str(info.value)
