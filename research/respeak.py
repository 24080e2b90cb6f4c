"""The same Echo-Synth scenes and sentences, spoken again by other voices: a cross-engine evaluation set.

Copies a dataset (frames, labels, splits) and re-speaks every expression with one of ``--voices`` of
``--engine``, at the expression's own speaking rate and SNR, so that two evaluations differ only in who spoke
the queries. The voice of each expression is drawn from ``--seed``; each expression JSON records the new
``voice``, ``gender`` and ``tts`` entry. For a model trained on espeak-ng only, every flite voice is held out::

    python research/respeak.py --data data/fresh --out data/fresh-flite --engine flite --voices slt,awb,rms,kal16
    echotrack eval --data data/fresh-flite --split test --backend onnx --out EVAL_DIR
"""

from __future__ import annotations

import argparse
import json
import shutil
import zlib
from pathlib import Path

import numpy as np
import soundfile as sf
from tqdm import tqdm

from model.data.tts import NOISE_KINDS, SAMPLE_RATE_HZ, add_noise, get_synthesizer


def respeak_expression(record: dict, engine: str, voice: str, rng: np.random.Generator) -> tuple[dict, np.ndarray]:
    """``(record, waveform_16k)``: the expression ``record`` with its sentence spoken by ``voice`` of ``engine``
    at the record's speed, with noise at its SNR; the record's voice fields updated."""
    synthesizer = get_synthesizer(engine)
    tts: dict = {"engine": engine, "voice": voice}
    pitches = synthesizer.pitches(voice)
    if pitches:
        tts["f0_mean_hz"] = float(pitches[rng.integers(len(pitches))])
    waveform, _ = synthesizer.speak(record["sentence"], voice, float(record.get("speed", 1.0)),
                                    tts.get("f0_mean_hz"))
    waveform = add_noise(waveform, record.get("snr_db"), rng, kind=NOISE_KINDS[rng.integers(len(NOISE_KINDS))])
    peak = float(np.max(np.abs(waveform))) if waveform.size else 0.0
    if peak > 0.99:
        waveform = waveform * (0.99 / peak)
    return {**record, "voice": voice, "gender": synthesizer.gender(voice), "tts": tts}, waveform


def respeak(data: Path, out: Path, engine: str, voices: list[str], seed: int = 0, progress: bool = True) -> int:
    """Write the re-spoken copy of ``data`` to ``out``; returns the number of expressions spoken."""
    if not (data / "expression").is_dir():
        raise FileNotFoundError(f"{data}: no expression/ folder (not an Echo-Synth dataset)")
    if out.exists():
        raise FileExistsError(f"{out} exists; choose a new --out")
    synthesizer = get_synthesizer(engine)
    synthesizer.check()
    unknown = [v for v in voices if v not in synthesizer.voices()]
    if unknown:
        raise ValueError(f"--voices: {', '.join(unknown)} not voices of {engine}")
    shutil.copytree(data, out, ignore=shutil.ignore_patterns("audio-expression"))
    expressions = sorted((out / "expression").glob("*/*.json"))
    for path in tqdm(expressions, desc=f"respeak ({engine})", disable=not progress):
        name = f"{path.parent.name}/{path.stem}"
        rng = np.random.default_rng([seed, zlib.crc32(name.encode())])  # per expression: order-independent
        record, waveform = respeak_expression(json.loads(path.read_text()), engine,
                                              voices[rng.integers(len(voices))], rng)
        path.write_text(json.dumps(record))
        audio = out / "audio-expression" / path.parent.name / f"{path.stem}.wav"
        audio.parent.mkdir(parents=True, exist_ok=True)
        sf.write(str(audio), waveform, SAMPLE_RATE_HZ, subtype="PCM_16")
    return len(expressions)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="an Echo-Synth dataset")
    p.add_argument("--out", type=Path, required=True, help="where the re-spoken copy goes (must not exist)")
    p.add_argument("--engine", required=True, help="speech engine: espeak or flite")
    p.add_argument("--voices", required=True, help="comma-separated voices of that engine")
    p.add_argument("--seed", type=int, default=0, help="draws each expression's voice (and pitch, noise)")
    args = p.parse_args(argv)
    voices = [v for v in args.voices.split(",") if v]
    count = respeak(args.data, args.out, args.engine, voices, args.seed)
    print(f"{count} expressions of {args.data} spoken by {args.engine} ({', '.join(voices)}) into {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
