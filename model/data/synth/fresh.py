"""Fresh evaluation draws: a seed, voices, speaking rates and noise levels that given Echo-Synth datasets did not use.

``echotrack synth --fresh-from DIR [--fresh-from DIR ...]`` reads what each dataset used (:func:`used_speech`:
its ``split.json`` generator entry and every expression file, so datasets written before the generator entry
listed engines count too), then :func:`fresh_draw` draws a new dataset's seed and speech from what is left:

- voices of every engine asked for, from the engine's ``voices()`` (espeak-ng: its English languages with every
  variant it ships; flite: its installed voices), leaving out every voice whose *speaker* was used (espeak-ng:
  the variant, so ``en-US+f3`` used rules out ``en+f3`` too), one voice per speaker, female and male in turn;
- speaking rates from :data:`SPEED_GRID` (a 0.05 grid on [0.6, 1.4]) and SNRs from :data:`SNR_GRID_DB`
  (integer dB), none of them used;
- a seed none of them used (from the operating system's entropy unless one is given).

How many of each are drawn is up to the caller (the command: the lengths of ``--voices``, ``--flite-voices``,
``--speeds``, ``--snr-db``); where fewer are left, all that are left.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model.data.tts import Synthesizer, get_synthesizer

SPEED_GRID = tuple(round(0.6 + 0.05 * i, 2) for i in range(17))  # 0.6, 0.65, ..., 1.4
SNR_GRID_DB = tuple(float(db) for db in range(0, 31))  # 0, 1, ..., 30 dB
_FRESH_STREAM = 0x66726573  # the choice of speech draws from SeedSequence([seed, this]), apart from the scenes


@dataclass
class UsedSpeech:
    """What some datasets used: voices per engine, speeds, SNRs (None: clean) and generator seeds."""

    voices: dict[str, set[str]] = field(default_factory=dict)
    speeds: set[float] = field(default_factory=set)
    snr_db: set[float | None] = field(default_factory=set)
    seeds: set[int] = field(default_factory=set)

    def add_generator(self, generator: Mapping) -> None:
        """The lists of a ``split.json`` generator entry (``voices`` are espeak-ng's; ``engines`` all of them)."""
        if "seed" in generator:
            self.seeds.add(int(generator["seed"]))
        for voice in generator.get("voices", []):
            self.voices.setdefault("espeak", set()).add(voice)
        for engine, names in generator.get("engines", {}).items():
            self.voices.setdefault(engine, set()).update(names)
        self.speeds.update(round(float(s), 6) for s in generator.get("speeds", []))
        self.snr_db.update(None if s is None else float(s) for s in generator.get("snr_db", []))

    def add_expression(self, record: Mapping) -> None:
        """The voice, speed and SNR of an expression file; one without ``tts`` was spoken by espeak-ng."""
        tts = record.get("tts") or {}
        voice = tts.get("voice", record.get("voice"))
        if isinstance(voice, str):
            self.voices.setdefault(tts.get("engine", "espeak"), set()).add(voice)
        if isinstance(record.get("speed"), (int, float)):
            self.speeds.add(round(float(record["speed"]), 6))
        if "snr_db" in record and (record["snr_db"] is None or isinstance(record["snr_db"], (int, float))):
            self.snr_db.add(None if record["snr_db"] is None else float(record["snr_db"]))

    def as_record(self) -> dict:
        """Sorted lists, for ``split.json`` (clean first among the SNRs)."""
        return {
            "voices": {engine: sorted(names) for engine, names in sorted(self.voices.items())},
            "speeds": sorted(self.speeds),
            "snr_db": sorted(self.snr_db, key=lambda s: -np.inf if s is None else s),
            "seeds": sorted(self.seeds),
        }


def used_speech(datasets: Iterable[str | Path]) -> UsedSpeech:
    """What the Echo-Synth datasets at ``datasets`` used; a folder with neither ``split.json`` nor expression
    files raises ``FileNotFoundError``."""
    used = UsedSpeech()
    for root in map(Path, datasets):
        split = root / "split.json"
        expressions = sorted((root / "expression").glob("*/*.json"))
        if not split.is_file() and not expressions:
            raise FileNotFoundError(f"--fresh-from {root}: no split.json and no expression files there")
        if split.is_file():
            used.add_generator(json.loads(split.read_text()).get("generator") or {})
        for path in expressions:
            used.add_expression(json.loads(path.read_text()))
    return used


@dataclass
class FreshDraw:
    """A fresh draw's seed and speech (``voices``: ``{engine: voices}``), the datasets it avoids and what they
    used, and notes on lists that came out shorter than asked."""

    seed: int
    voices: dict[str, list[str]]
    speeds: list[float]
    snr_db: list[float]
    datasets: list[str]
    used: UsedSpeech
    notes: list[str] = field(default_factory=list)

    def record(self) -> dict:
        """``split.json``'s ``generator.fresh_from``: the datasets and what they used."""
        return {"datasets": self.datasets, "used": self.used.as_record()}

    def describe(self) -> str:
        """What was chosen and what was left out, for the command's output."""
        used = self.used.as_record()
        lines = [f"fresh draw, none of it used by {', '.join(self.datasets)}:", f"  seed: {self.seed}"]
        for engine, names in self.voices.items():
            synthesizer = get_synthesizer(engine)
            lines.append(f"  {engine} voices: " + ", ".join(f"{v} ({synthesizer.gender(v)})" for v in names))
        lines.append("  speeds: " + ", ".join(f"{s:g}" for s in self.speeds))
        lines.append("  SNRs (dB): " + ", ".join(f"{s:g}" for s in self.snr_db))
        for engine, names in used["voices"].items():
            lines.append(f"  used {engine} voices (their speakers left out): {', '.join(names)}")
        lines.append("  used speeds: " + ", ".join(f"{s:g}" for s in used["speeds"]))
        lines.append("  used SNRs (dB): " + ", ".join("clean" if s is None else f"{s:g}" for s in used["snr_db"]))
        lines.append("  used seeds: " + ", ".join(map(str, used["seeds"])))
        return "\n".join(lines + [f"  note: {n}" for n in self.notes])


def _new_seed(used: set[int]) -> int:
    while True:
        seed = int(np.random.SeedSequence().entropy % 2**31)
        if seed not in used:
            return seed


def _fresh_voices(synthesizer: Synthesizer, used: set[str], count: int, rng) -> list[str]:
    """``count`` voices (fewer if fewer are left) of distinct unused speakers, female and male in turn."""
    used_speakers = {synthesizer.speaker(v) for v in used}
    by_speaker: dict[str, list[str]] = {}
    for voice in synthesizer.voices():
        speaker = synthesizer.speaker(voice)
        if voice not in used and speaker not in used_speakers:
            by_speaker.setdefault(speaker, []).append(voice)
    if not by_speaker:
        raise ValueError(f"--fresh-from: the given datasets used every {synthesizer.name} speaker; "
                         f"leave {synthesizer.name} out of --engines")
    speakers = sorted(by_speaker)
    female = [s for s in speakers if synthesizer.gender(by_speaker[s][0]) == "female"]
    other = [s for s in speakers if s not in female]
    female, other = ([group[int(i)] for i in rng.permutation(len(group))] for group in (female, other))
    in_turn = [s for pair in zip(female, other) for s in pair]
    in_turn += female[len(other):] + other[len(female):]
    chosen = in_turn[:count]
    return sorted(by_speaker[s][int(rng.integers(len(by_speaker[s])))] for s in chosen)


def _fresh_values(grid: tuple[float, ...], used: set, count: int, rng, what: str) -> list[float]:
    pool = [g for g in grid if not any(u is not None and abs(u - g) < 1e-6 for u in used)]
    if not pool:
        raise ValueError(f"--fresh-from: the given datasets used every value of the {what} grid")
    picked = rng.choice(len(pool), size=min(count, len(pool)), replace=False)
    return sorted(pool[int(i)] for i in picked)


def fresh_draw(datasets: Iterable[str | Path], voice_counts: Mapping[str, int], num_speeds: int, num_snrs: int,
               seed: int | None = None) -> FreshDraw:
    """Draw a seed and ``voice_counts[engine]`` voices of each engine, ``num_speeds`` speeds and ``num_snrs`` SNRs
    that none of ``datasets`` used (module docstring). ``seed`` None draws one; a used one raises ValueError.
    The same datasets and seed give the same draw."""
    datasets = [str(d) for d in datasets]
    used = used_speech(datasets)
    if seed is None:
        seed = _new_seed(used.seeds)
    elif seed in used.seeds:
        raise ValueError(f"--seed {seed}: a seed the --fresh-from datasets used; leave --seed out to draw one")
    rng = np.random.default_rng([seed, _FRESH_STREAM])
    draw = FreshDraw(seed, {}, [], [], datasets, used)
    for engine, count in voice_counts.items():
        synthesizer = get_synthesizer(engine)
        synthesizer.check()
        draw.voices[engine] = _fresh_voices(synthesizer, used.voices.get(engine, set()), count, rng)
    draw.speeds = _fresh_values(SPEED_GRID, used.speeds, num_speeds, rng, "speed")
    draw.snr_db = _fresh_values(SNR_GRID_DB, used.snr_db, num_snrs, rng, "SNR")
    asked = {**{f"{e} voices": c for e, c in voice_counts.items()}, "speeds": num_speeds, "SNRs": num_snrs}
    got = {**{f"{e} voices": len(v) for e, v in draw.voices.items()}, "speeds": len(draw.speeds),
           "SNRs": len(draw.snr_db)}
    draw.notes = [f"{what}: only {got[what]} unused, {count} asked for" for what, count in asked.items()
                  if got[what] < count]
    return draw
