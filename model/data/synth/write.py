"""Writing an Echo-Synth benchmark in the Echo-KITTI layout (the package docstring lists the files), and the
``echotrack synth`` command that does it."""

from __future__ import annotations

import argparse
import json
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import soundfile as sf
from tqdm import tqdm

from model.data.layouts import ATTRIBUTES_TEMPLATE
from model.data.synth.draw import render_video
from model.data.synth.fresh import fresh_draw
from model.data.synth.scenes import CLASSES, COLOURS, SceneObject, position_of
from model.data.synth.sentences import Query, choose_expressions, slug
from model.data.tts import NOISE_KINDS, SAMPLE_RATE_HZ, add_noise, get_synthesizer


def _write_attributes(out: Path, video: str, objects: list[SceneObject], num_frames: int) -> None:
    """The colour and per-frame motion and position of every object of ``video`` (package docstring)."""
    record = {
        "colour": {str(o.obj_id): o.colour for o in objects},
        "motion": {str(o.obj_id): [o.motion[t] for t in range(num_frames)] for o in objects},
        "position": {str(o.obj_id): [position_of(o.x_m[t]) for t in range(num_frames)] for o in objects},
    }
    path = out / ATTRIBUTES_TEMPLATE.format(video=video)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1) + "\n")


def write_attribute_files(out_dir: str | Path, progress: bool = True) -> int:
    """Write the object attribute files of an Echo-Synth dataset generated before they existed.

    The scenes are drawn again from the generator arguments in ``split.json`` (a video's scene is the first
    thing its random stream draws, so this reproduces it exactly); images, labels and audio are not
    touched. Returns the number of files written.
    """
    out = Path(out_dir)
    split_path = out / "split.json"
    if not split_path.is_file():
        raise FileNotFoundError(f"{split_path} not found: not an Echo-Synth dataset")
    generator = json.loads(split_path.read_text()).get("generator")
    if not generator:
        raise ValueError(f"{split_path} has no 'generator' entry: not written by echotrack synth")
    num_videos, num_frames = int(generator["num_videos"]), int(generator["num_frames"])
    size_hw = tuple(int(s) for s in generator["size_hw"])
    children = np.random.SeedSequence(int(generator["seed"])).spawn(num_videos)
    for i, child in enumerate(tqdm(children, desc="attributes", disable=not progress)):
        _, objects, _, _ = render_video(np.random.default_rng(child), num_frames, size_hw)
        _write_attributes(out, f"{i:04d}", objects, num_frames)
    return num_videos


def _engine_voices(voices: Sequence[str] | Mapping[str, Sequence[str]]) -> dict[str, list[str]]:
    """``{engine: [voice, ...]}`` of ``generate``'s ``voices``: a plain list is espeak-ng's voices."""
    if isinstance(voices, Mapping):
        return {engine: list(names) for engine, names in voices.items()}
    return {"espeak": list(voices)}


def _validate(num_videos, num_frames, size_hw, voices, speeds, snr_db, test_fraction, renditions) -> None:
    if num_videos < 1:
        raise ValueError(f"num_videos: expected >= 1, got {num_videos}")
    if num_frames < 2:
        raise ValueError(f"num_frames: expected >= 2, got {num_frames}")
    if len(size_hw) != 2 or min(size_hw) < 32:
        raise ValueError(f"size_hw: expected (height, width) with both >= 32, got {size_hw}")
    if not voices:
        raise ValueError("voices: expected at least one speech engine")
    for engine, names in voices.items():
        get_synthesizer(engine)
        if not names:
            raise ValueError(f"voices: expected at least one {engine} voice name")
    if not speeds or any(not 0.5 <= s <= 1.5 for s in speeds):
        raise ValueError(f"speeds: expected a non-empty list of factors in 0.5..1.5, got {speeds}")
    if not snr_db:
        raise ValueError("snr_db: expected a non-empty list of SNRs in dB (None = clean)")
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction: expected a value in [0, 1), got {test_fraction}")
    if not isinstance(renditions, int) or renditions < 1:
        raise ValueError(f"renditions: expected a positive integer, got {renditions!r}")


def _split_videos(names: list[str], seed: int, test_fraction: float) -> tuple[list[str], list[str]]:
    """``(train, test)`` videos: a ``test_fraction`` share (at least one, never all) drawn from ``seed``."""
    num_videos = len(names)
    num_test = min(max(1, round(test_fraction * num_videos)), max(1, num_videos - 1))
    order = np.random.default_rng([seed, num_videos]).permutation(num_videos)
    test = sorted(names[i] for i in order[:num_test])
    return [n for n in names if n not in test], test


@dataclass
class _Speech:
    """The voices (``(engine, voice)`` pairs), speaking rates and noise levels each spoken expression draws one
    of; ``renditions`` per sentence."""

    voices: list[tuple[str, str]]
    speeds: list[float]
    snr_db: list[float | None]
    renditions: int

    def speak(self, sentence: str, draw) -> tuple[dict, float, float | None, np.ndarray]:
        """``(tts, speed, snr_db, waveform_16k)`` of ``sentence``, spoken by a voice drawn from ``draw`` (with a
        drawn pitch, for an engine that draws one), at a drawn speed, with drawn noise; ``tts`` is
        ``{"engine", "voice"[, "f0_mean_hz"]}``; the waveform peaks at 0.99 at most. An espeak-ng voice draws
        exactly what it drew before other engines existed."""
        engine, voice = self.voices[draw.integers(len(self.voices))]
        speed = float(self.speeds[draw.integers(len(self.speeds))])
        snr = self.snr_db[draw.integers(len(self.snr_db))]
        synthesizer = get_synthesizer(engine)
        tts: dict = {"engine": engine, "voice": voice}
        pitches = synthesizer.pitches(voice)
        if pitches:
            tts["f0_mean_hz"] = float(pitches[draw.integers(len(pitches))])
        waveform_16k, _ = synthesizer.speak(sentence, voice, speed, tts.get("f0_mean_hz"))
        noise_kind = NOISE_KINDS[draw.integers(len(NOISE_KINDS))]
        waveform_16k = add_noise(waveform_16k, snr, draw, kind=noise_kind)
        peak = float(np.max(np.abs(waveform_16k)))
        if peak > 0.99:
            waveform_16k = waveform_16k * (0.99 / peak)
        return tts, speed, snr, waveform_16k


def _write_frames(out: Path, video: str, frames, visible, size_hw: tuple[int, int]) -> None:
    """The images and ``labels_with_ids`` files of one video (boxes normalised, top-left ``xywh``)."""
    image_dir = out / "KITTI" / "training" / "image_02" / video
    label_dir = out / "KITTI" / "labels_with_ids" / "image_02" / video
    image_dir.mkdir(parents=True, exist_ok=True)
    label_dir.mkdir(parents=True, exist_ok=True)
    height, width = size_hw
    for t, (frame, in_view) in enumerate(zip(frames, visible)):
        cv2.imwrite(str(image_dir / f"{t:06d}.png"), frame)
        lines = [
            f"{CLASSES.index(o.cls)} {o.obj_id} {b[0] / width:.6f} {b[1] / height:.6f} "
            f"{b[2] / width:.6f} {b[3] / height:.6f}\n"
            for o, b in in_view
        ]
        (label_dir / f"{t:06d}.txt").write_text("".join(lines))


def _expression_record(video: str, query: Query, label, sentence: str, length: str, condition: str,
                       tts: dict, speed: float, snr: float | None) -> dict:
    """The expression file of one spoken expression (package docstring)."""
    return {
        "label": label,
        "ignore": [],
        "video_name": video,
        "sentence": sentence,
        "voice": tts["voice"],
        "gender": get_synthesizer(tts["engine"]).gender(tts["voice"]),
        "speed": speed,
        "snr_db": snr,
        "condition": condition,
        "length": length,
        "attributes": {"class": query.noun, "colour": query.colour, "position": query.position,
                       "motion": query.motion},
        "tts": tts,
    }


def _write_expressions(out: Path, video: str, condition: str, visible, num_frames: int, rng, extra_rng,
                       speech: _Speech) -> list[str]:
    """Choose one video's expressions and write each rendition's audio and expression file; returns their
    ``<video>+<name>`` seqmap rows. The first rendition draws from ``rng``, the others from ``extra_rng``."""
    expression_dir, audio_dir = out / "expression" / video, out / "audio-expression" / video
    expression_dir.mkdir(parents=True, exist_ok=True)
    audio_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for index, (query, label) in enumerate(choose_expressions(rng, visible, num_frames)):
        length = "short" if rng.random() < 0.5 else "long"
        sentence = query.sentence(length)
        for rendition in range(speech.renditions):
            tts, speed, snr, waveform_16k = speech.speak(sentence, rng if rendition == 0 else extra_rng)
            name = f"{index:02d}-{slug(query.sentence('short'))}" + (f"-r{rendition}" if rendition else "")
            sf.write(str(audio_dir / f"{name}.wav"), waveform_16k, SAMPLE_RATE_HZ, subtype="PCM_16")
            record = _expression_record(video, query, label, sentence, length, condition, tts, speed, snr)
            (expression_dir / f"{name}.json").write_text(json.dumps(record, indent=1) + "\n")
            rows.append(f"{video}+{name}")
    return rows


def _write_split_files(out: Path, rows: dict[str, list[str]], train: list[str], test: list[str],
                       generator: dict) -> None:
    """``seqmap-train.txt``, ``seqmap-test.txt`` and ``split.json``."""
    for split, split_rows in rows.items():
        (out / f"seqmap-{split}.txt").write_text("name\n" + "".join(f"{r}\n" for r in split_rows))
    split_info = {
        "train": train,
        "test": test,
        "size_hw": generator["size_hw"],
        "classes": list(CLASSES),
        "colours": list(COLOURS),
        "generator": generator,
    }
    (out / "split.json").write_text(json.dumps(split_info, indent=1) + "\n")


def _check_speech(voices: dict[str, list[str]]) -> None:
    """Fail before rendering anything: every engine is installed (else the message says how to install it)
    and knows every voice given for it."""
    for engine in voices:
        get_synthesizer(engine).check()
    for engine, names in voices.items():
        for voice in names:
            get_synthesizer(engine).speak("test", voice)


def _generator_record(num_videos, num_frames, seed, voices: dict[str, list[str]], speeds, snr_db, size_hw,
                      test_fraction, renditions, fresh_from: Mapping | None) -> dict:
    """``split.json``'s ``generator`` entry: the arguments that drew the dataset. ``voices`` lists espeak-ng's
    voices; ``engines`` (``{engine: voices}``) is there when other engines spoke, and ``fresh_from`` (what the
    datasets of a fresh draw used) for a fresh draw; an espeak-only dataset keeps the entry it always had."""
    return {
        "num_videos": num_videos,
        "num_frames": num_frames,
        "seed": seed,
        "voices": list(voices.get("espeak", [])),
        **({"engines": voices} if list(voices) != ["espeak"] else {}),
        "speeds": [float(s) for s in speeds],
        "snr_db": list(snr_db),
        "size_hw": list(size_hw),
        "test_fraction": test_fraction,
        **({"renditions": renditions} if renditions > 1 else {}),  # K=1 datasets stay as they were
        **({"fresh_from": dict(fresh_from)} if fresh_from is not None else {}),
    }


def generate(
    out_dir: str | Path,
    num_videos: int,
    num_frames: int,
    seed: int,
    voices: Sequence[str] | Mapping[str, Sequence[str]],
    speeds: list[float],
    snr_db: list[float | None],
    size_hw: tuple[int, int] = (224, 384),
    test_fraction: float = 0.25,
    progress: bool = True,
    renditions: int = 1,
    fresh_from: Mapping | None = None,
) -> dict:
    """Write an Echo-Synth benchmark to ``out_dir`` (layout in the package docstring); returns a summary.

    ``voices`` are espeak-ng voices, or ``{engine: voices}`` for several engines (``model.data.tts.SYNTHESIZERS``):
    each expression draws one of all the ``(engine, voice)`` pairs. ``fresh_from`` is recorded in ``split.json``
    (``fresh.FreshDraw.record``). The same arguments give byte-identical files: video ``i`` draws from its own
    ``SeedSequence(seed)`` child, so it does not depend on how many videos are generated.
    """
    size_hw = tuple(int(s) for s in size_hw)
    voices = _engine_voices(voices)
    _validate(num_videos, num_frames, size_hw, voices, speeds, snr_db, test_fraction, renditions)
    _check_speech(voices)
    started = time.perf_counter()
    out = Path(out_dir)
    names = [f"{i:04d}" for i in range(num_videos)]
    train, test = _split_videos(names, seed, test_fraction)
    pairs = [(engine, voice) for engine, listed in voices.items() for voice in listed]
    speech = _Speech(pairs, speeds, snr_db, renditions)
    rows: dict[str, list[str]] = {"train": [], "test": []}
    num_files = num_expressions = 0
    children = np.random.SeedSequence(seed).spawn(num_videos)
    for video, child in tqdm(list(zip(names, children)), desc="echo-synth", disable=not progress):
        rng = np.random.default_rng(child)
        extra_rng = np.random.default_rng(child.spawn(1)[0])  # renditions 2..K: rng's draws stay as for K=1
        condition, objects, frames, visible = render_video(rng, num_frames, size_hw)
        _write_attributes(out, video, objects, num_frames)
        _write_frames(out, video, frames, visible, size_hw)
        written = _write_expressions(out, video, condition, visible, num_frames, rng, extra_rng, speech)
        rows["test" if video in test else "train"] += written
        num_files += 2 * num_frames + 2 * len(written)
        num_expressions += len(written)
    generator = _generator_record(num_videos, num_frames, seed, voices, speeds, snr_db, size_hw, test_fraction,
                                  renditions, fresh_from)
    _write_split_files(out, rows, train, test, generator)
    num_files += 3
    return {
        "out_dir": str(out),
        "videos": num_videos,
        "frames": num_videos * num_frames,
        "expressions": num_expressions,
        "files": num_files,
        "train": train,
        "test": test,
        "seconds": time.perf_counter() - started,
    }


# ----------------------------------------------------------------------------- command line


def _parse_snr(item: str) -> float | None:
    return None if item.strip().lower() in ("none", "clean", "inf") else float(item)


# The ``echotrack synth`` option that lists each engine's voices (``args.<this>``, comma-separated).
ENGINE_VOICE_OPTIONS = {"espeak": "voices", "flite": "flite_voices"}


def _comma_list(text: str) -> list[str]:
    return [item.strip() for item in text.split(",") if item.strip()]


def _speech_arguments(args: argparse.Namespace) -> tuple[int, dict[str, list[str]], list[float], list, dict | None]:
    """``(seed, voices, speeds, snr_db, fresh_from)`` of the ``echotrack synth`` arguments: as given, or, with
    ``--fresh-from``, a fresh draw (``fresh.fresh_draw``; the given lists only say how many), printed."""
    engines = _comma_list(getattr(args, "engines", "espeak"))
    if not engines:
        raise ValueError("--engines: expected at least one of " + ", ".join(ENGINE_VOICE_OPTIONS))
    for engine in engines:
        if engine not in ENGINE_VOICE_OPTIONS:
            raise ValueError(f"--engines: unknown speech engine {engine!r}; expected {', '.join(ENGINE_VOICE_OPTIONS)}")
    voices = {e: _comma_list(getattr(args, ENGINE_VOICE_OPTIONS[e], ",".join(get_synthesizer(e).default_voices)))
              for e in engines}
    speeds = [float(s) for s in _comma_list(args.speeds)]
    snr_db = [_parse_snr(s) for s in _comma_list(args.snr_db)]
    if not getattr(args, "fresh_from", None):
        return (0 if args.seed is None else args.seed), voices, speeds, snr_db, None
    draw = fresh_draw(args.fresh_from, {e: len(v) for e, v in voices.items()}, len(speeds), len(snr_db), args.seed)
    print(draw.describe(), flush=True)
    return draw.seed, draw.voices, draw.speeds, list(draw.snr_db), draw.record()


def run_from_args(args: argparse.Namespace) -> None:
    """Parse the ``echotrack synth`` arguments, generate, and print a summary."""
    if getattr(args, "attributes_only", False):
        count = write_attribute_files(args.out)
        where = Path(args.out) / ATTRIBUTES_TEMPLATE.format(video="*")
        print(f"object attributes of {count} videos written to {where}")
        return
    match = re.fullmatch(r"(\d+)x(\d+)", args.size.strip())
    if match is None:
        raise ValueError(f"--size: expected HxW such as 224x384, got {args.size!r}")
    seed, voices, speeds, snr_db, fresh_from = _speech_arguments(args)
    summary = generate(
        args.out,
        args.videos,
        args.frames,
        seed,
        voices=voices,
        speeds=speeds,
        snr_db=snr_db,
        size_hw=(int(match.group(1)), int(match.group(2))),
        test_fraction=args.test_fraction,
        renditions=args.renditions,
        fresh_from=fresh_from,
    )
    print(
        f"Echo-Synth written to {summary['out_dir']}: {summary['videos']} videos "
        f"({len(summary['train'])} train, {len(summary['test'])} test), {summary['frames']} frames, "
        f"{summary['expressions']} expressions, {summary['files']} files in {summary['seconds']:.1f} s"
        + (f", seed {seed}" if fresh_from is not None else "")
    )
