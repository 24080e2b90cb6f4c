"""Echo-Synth: a procedural synthetic AR-MOT benchmark written in the Echo-KITTI layout.

It follows the paper's benchmark recipe (Sec. "Established Benchmarks", Annotation Rules): every object
has a class, a colour, a position and a movement; an *object-language relationship library* maps each
attribute combination to the frame IDs where an object has it, and each expression is the sentence for
one combination, spoken (``model.data.tts``) by a male or female voice at some speed and noise level.
Short and long sentences stand in for Echo-KITTI and Echo-KITTI+.

Scenes are dash-cam views of a three-lane road in perspective: a pin-hole camera at height
``_CAMERA_HEIGHT_M`` looks along the road; a ground point at lateral offset X and depth Z (metres) projects
to ``u = cx + f X / Z``, ``v = horizon + f h / Z``. Objects move in world coordinates while the ego car
drives at its own speed, so parked objects approach, vehicles ahead recede and oncoming ones grow.
Position and movement are labelled **per frame** ("turning-left" only while the lateral drift lasts,
"left"/"ahead"/"right" from the lane the object is in), so a sentence's referred set changes over time.

Layout written under ``out_dir`` (ARCHITECTURE.md, "Dataset layout")::

    KITTI/training/image_02/<video>/<frame:06d>.png
    KITTI/labels_with_ids/image_02/<video>/<frame:06d>.txt   class_id obj_id x y w h  (normalised, top-left)
    expression/<video>/<name>.json   {"label": {"<frame>": [ids]}, "ignore": [], "video_name", "sentence",
                                      "voice", "gender", "speed", "snr_db", "condition", "length",
                                      "attributes"}; every frame 0..F-1 has a key (empty list allowed)
    audio-expression/<video>/<name>.wav   16 kHz mono PCM-16
    KITTI/attributes/image_02/<video>.json   {"colour": {"<obj_id>": colour}, "motion": {"<obj_id>": [motion
                                      of every frame 0..F-1]}, "position": (the same)}: each object's
                                      attributes, for the attribute auxiliary loss
                                      (``train.attribute_aux_weight``) and diagnostics; not in Echo-KITTI
    seqmap-train.txt, seqmap-test.txt     "name" then "<video>+<name>" rows
    split.json                            train/test videos, size, classes, colours, generator arguments

With ``renditions=K > 1`` each expression is spoken K times, by independently drawn voices, speeds and
noise, and written as K expressions of its video (``<name>``, ``<name>-r1``, ...; same labels and
sentence): more voices per sentence for training, in the layout every loader reads. The first rendition
is the one ``renditions=1`` writes, so the scenes, sentences and first audio do not depend on K.
"""

from __future__ import annotations

import argparse
import json
import re
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import soundfile as sf
from tqdm import tqdm

# The benchmark's attribute vocabularies are the attribute files' (re-exported: synth.MOTIONS etc.).
from model.data.datasets import ATTRIBUTE_COLOURS as COLOURS
from model.data.datasets import ATTRIBUTE_MOTIONS as MOTIONS  # noqa: F401
from model.data.datasets import ATTRIBUTE_POSITIONS as POSITIONS  # noqa: F401
from model.data.datasets import ATTRIBUTES_TEMPLATE
from model.data.tts import NOISE_KINDS, SAMPLE_RATE_HZ, add_noise, synthesize, voice_gender

CLASSES = ("car", "truck", "bus", "pedestrian", "cyclist", "motorcycle")
CONDITIONS = ("daylight", "night", "rain", "overexposure", "underexposure")
VEHICLES = ("car", "truck", "bus")  # what "vehicles" refers to

_COLOUR_BGR = {
    "red": (35, 35, 200),
    "black": (28, 25, 25),
    "blue": (200, 70, 30),
    "gray": (128, 128, 128),
    "yellow": (30, 205, 235),
    "white": (240, 240, 240),
}
_SIZE_M = {  # (width, height) of the silhouette
    "car": (1.8, 1.5),
    "truck": (2.5, 3.6),
    "bus": (2.6, 3.0),
    "pedestrian": (0.6, 1.75),
    "cyclist": (1.7, 1.8),
    "motorcycle": (2.0, 1.5),
}
_CLASS_WEIGHTS = np.array([0.36, 0.11, 0.09, 0.2, 0.12, 0.12])
_CAMERA_HEIGHT_M = 1.5
_LANE_M = 3.5
_ROAD_HALF_M = 1.5 * _LANE_M
_FPS = 10.0
_MIN_BOX_PX = 4.0
_MIN_DEPTH_M = 2.0


@dataclass
class _Object:
    """One object's world-space trajectory: ``x_m``/``z_m`` relative to the camera, ``[F]`` each."""

    obj_id: int
    cls: str
    colour: str
    x_m: np.ndarray
    z_m: np.ndarray
    motion: list[str]  # per frame
    facing: str  # "rear", "front" or "side"


@dataclass
class _Camera:
    height: int
    width: int
    focal_px: float
    cx: float
    horizon_y: float

    def project(self, x_m, z_m):
        return self.cx + self.focal_px * x_m / z_m, self.horizon_y + self.focal_px * _CAMERA_HEIGHT_M / z_m


def position_of(x_m: float) -> str:
    """Lane-relative position: the ego lane is "ahead", lanes and roadside beyond it "left"/"right"."""
    if x_m < -_LANE_M / 2:
        return "left"
    return "right" if x_m > _LANE_M / 2 else "ahead"


def _sample_object(rng, obj_id: int, num_frames: int, ego_speed: float, palette: list[str]) -> _Object:
    """Draw a class, a colour from ``palette`` and a behaviour; integrate the trajectory over the frames."""
    cls = CLASSES[rng.choice(len(CLASSES), p=_CLASS_WEIGHTS)]
    colour = str(palette[rng.integers(len(palette))])
    dt = 1.0 / _FPS
    vx, vz = np.zeros(num_frames), np.zeros(num_frames)  # world velocities, m/s
    side = rng.choice([-1.0, 1.0])
    if cls == "pedestrian":
        behaviour = rng.choice(["crossing", "sidewalk", "standing"], p=[0.45, 0.25, 0.3])
        z0 = rng.uniform(7.0, 35.0)
        if behaviour == "crossing":
            x0 = side * rng.uniform(3.0, 8.0)
            vx[:] = -side * rng.uniform(1.0, 1.8)
        else:
            x0 = side * rng.uniform(_ROAD_HALF_M + 0.5, _ROAD_HALF_M + 3.0)
            vz[:] = rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 1.6) if behaviour == "sidewalk" else 0.0
        facing = "front"
    else:
        options, probs = ["same", "oncoming", "parked", "turning", "stopping"], [0.3, 0.25, 0.15, 0.2, 0.1]
        behaviour = rng.choice(options, p=probs)
        if behaviour == "turning":
            base = rng.choice(["same", "oncoming"], p=[0.6, 0.4])
        else:
            base = "same" if behaviour == "stopping" else behaviour
        if base == "same":
            x0 = rng.choice([-_LANE_M, 0.0, _LANE_M]) if cls != "cyclist" else side * (_ROAD_HALF_M - 0.6)
            z0 = rng.uniform(8.0, 45.0)
            vz[:] = ego_speed + rng.uniform(0.5, 4.0)
            facing = "rear"
        elif base == "oncoming":
            x0 = -_LANE_M if cls != "cyclist" else -(_ROAD_HALF_M - 0.6)
            z0 = rng.uniform(20.0, 55.0)
            vz[:] = -rng.uniform(5.0, 12.0) if cls != "cyclist" else -rng.uniform(3.0, 6.0)
            facing = "front"
        else:  # parked at the roadside
            x0 = side * rng.uniform(_ROAD_HALF_M + 0.8, _ROAD_HALF_M + 2.0)
            z0 = rng.uniform(6.0, 45.0)
            facing = rng.choice(["rear", "front"])
        if behaviour == "turning":  # lateral drift during part of the video only
            start = int(rng.integers(0, max(1, num_frames // 2)))
            stop = min(num_frames, start + max(2, int(rng.uniform(0.3, 0.6) * num_frames)))
            vx[start:stop] = rng.choice([-1.0, 1.0]) * rng.uniform(2.0, 4.0)
        elif behaviour == "stopping":  # brakes to a halt from a random frame on
            brake = int(rng.integers(1, max(2, num_frames - 1)))
            vz[brake:] = np.maximum(vz[brake] - 8.0 * dt * np.arange(1, num_frames - brake + 1), 0.0)
        if cls in ("cyclist", "motorcycle"):
            facing = "side"
    x_m = x0 + np.concatenate([[0.0], np.cumsum(vx[:-1] * dt)])
    z_m = z0 + np.concatenate([[0.0], np.cumsum((vz[:-1] - ego_speed) * dt)])
    if cls == "pedestrian":
        motion = ["walking" if abs(vx[t]) + abs(vz[t]) > 0.3 else "standing" for t in range(num_frames)]
    else:
        motion = []
        for t in range(num_frames):
            if abs(vx[t]) > 0.5:
                motion.append("turning-left" if vx[t] < 0 else "turning-right")
            elif abs(vz[t]) < 0.3:
                motion.append("stopped")
            else:
                motion.append("same-direction" if vz[t] > 0 else "oncoming")
    return _Object(obj_id, cls, colour, x_m, z_m, motion, str(facing))


def _box_px(obj: _Object, t: int, cam: _Camera) -> np.ndarray | None:
    """Unclipped ``[x0, y0, w, h]`` in pixels at frame ``t``, or None when behind the near plane."""
    z = obj.z_m[t]
    if z < _MIN_DEPTH_M:
        return None
    u, v = cam.project(obj.x_m[t], z)
    w_m, h_m = _SIZE_M[obj.cls]
    w, h = cam.focal_px * w_m / z, cam.focal_px * h_m / z
    return np.array([u - w / 2, v - h, w, h])


def _clip_box(box: np.ndarray, cam: _Camera) -> np.ndarray | None:
    x0, y0 = max(box[0], 0.0), max(box[1], 0.0)
    x1, y1 = min(box[0] + box[2], cam.width), min(box[1] + box[3], cam.height)
    if x1 - x0 < _MIN_BOX_PX or y1 - y0 < _MIN_BOX_PX:
        return None
    return np.array([x0, y0, x1 - x0, y1 - y0])


# ----------------------------------------------------------------------------- drawing


def _pts(*xy) -> np.ndarray:
    return np.round(np.array(xy, dtype=np.float64)).astype(np.int32).reshape(-1, 1, 2)


def _rect(img, x0, y0, x1, y1, colour) -> None:
    cv2.rectangle(img, (round(x0), round(y0)), (round(x1), round(y1)), colour, -1)


def _wheels(img, x, y, w, h, top: float) -> None:
    _rect(img, x + 0.06 * w, y + top * h, x + 0.26 * w, y + h, (20, 20, 20))
    _rect(img, x + 0.74 * w, y + top * h, x + 0.94 * w, y + h, (20, 20, 20))


def _lights(img, x, y, w, h, facing: str, row: float, night: bool) -> None:
    colour = (210, 240, 255) if facing == "front" else (30, 30, 230)
    r = max(1, round(0.07 * w))
    for cx in (x + 0.15 * w, x + 0.85 * w):
        if night:
            cv2.circle(img, (round(cx), round(y + row * h)), 3 * r, tuple(0.5 * c for c in colour), -1)
        cv2.circle(img, (round(cx), round(y + row * h)), r, colour, -1)


def _draw_object(img, obj: _Object, box: np.ndarray, t: int, night: bool) -> None:
    x, y, w, h = box
    body = tuple(float(c) * (0.6 if night else 1.0) for c in _COLOUR_BGR[obj.colour])
    glass, dark = (70, 60, 50), (30, 30, 40)
    if obj.cls == "car":
        _wheels(img, x, y, w, h, 0.78)
        _rect(img, x, y + 0.42 * h, x + w, y + 0.86 * h, body)
        cv2.fillPoly(
            img,
            [_pts(x + 0.12 * w, y + 0.45 * h, x + 0.24 * w, y, x + 0.76 * w, y, x + 0.88 * w, y + 0.45 * h)],
            body,
        )
        cv2.fillPoly(
            img,
            [
                _pts(
                    x + 0.2 * w,
                    y + 0.42 * h,
                    x + 0.29 * w,
                    y + 0.1 * h,
                    x + 0.71 * w,
                    y + 0.1 * h,
                    x + 0.8 * w,
                    y + 0.42 * h,
                )
            ],
            glass,
        )
        _lights(img, x, y, w, h, obj.facing, 0.55, night)
    elif obj.cls == "truck":
        _wheels(img, x, y, w, h, 0.86)
        _rect(img, x, y, x + w, y + 0.88 * h, body)
        if obj.facing == "front":  # cab with windshield under the cargo box
            _rect(img, x + 0.12 * w, y + 0.42 * h, x + 0.88 * w, y + 0.6 * h, glass)
            _rect(img, x + 0.25 * w, y + 0.7 * h, x + 0.75 * w, y + 0.84 * h, dark)
        else:  # cargo doors
            _rect(img, x + 0.49 * w, y + 0.04 * h, x + 0.51 * w, y + 0.84 * h, dark)
            _rect(img, x, y + 0.84 * h, x + w, y + 0.9 * h, dark)
        _lights(img, x, y, w, h, obj.facing, 0.8, night)
    elif obj.cls == "bus":
        _wheels(img, x, y, w, h, 0.88)
        _rect(img, x, y, x + w, y + 0.92 * h, body)
        _rect(img, x + 0.06 * w, y + 0.14 * h, x + 0.94 * w, y + 0.55 * h, glass)
        _rect(img, x + 0.2 * w, y + 0.03 * h, x + 0.8 * w, y + 0.1 * h, (20, 140, 250))  # route sign
        _lights(img, x, y, w, h, obj.facing, 0.78, night)
    elif obj.cls == "pedestrian":
        swing = 0.12 * w * np.sin(0.9 * t) if obj.motion[t] == "walking" else 0.0
        _rect(img, x + 0.22 * w + swing, y + 0.55 * h, x + 0.45 * w + swing, y + h, dark)
        _rect(img, x + 0.55 * w - swing, y + 0.55 * h, x + 0.78 * w - swing, y + h, dark)
        _rect(img, x + 0.1 * w, y + 0.17 * h, x + 0.9 * w, y + 0.58 * h, body)
        cv2.circle(
            img, (round(x + 0.5 * w), round(y + 0.09 * h)), max(1, round(0.09 * h)), (130, 160, 200), -1
        )
    else:  # cyclist / motorcycle, side view
        thick = max(1, round(0.05 * h)) if obj.cls == "cyclist" else -1
        r = max(1, round(0.2 * h))
        for cx in (x + 0.2 * w, x + 0.8 * w):
            cv2.circle(img, (round(cx), round(y + h - r)), r, (25, 25, 25), thick)
        if obj.cls == "cyclist":
            cv2.line(
                img,
                (round(x + 0.2 * w), round(y + h - r)),
                (round(x + 0.8 * w), round(y + h - r)),
                (90, 90, 90),
                max(1, round(0.04 * h)),
            )
            rider = body
        else:
            cv2.fillPoly(
                img,
                [
                    _pts(
                        x + 0.25 * w,
                        y + 0.62 * h,
                        x + 0.4 * w,
                        y + 0.45 * h,
                        x + 0.72 * w,
                        y + 0.45 * h,
                        x + 0.82 * w,
                        y + 0.68 * h,
                    )
                ],
                body,
            )
            rider = dark
        cv2.fillPoly(
            img,
            [
                _pts(
                    x + 0.38 * w,
                    y + 0.6 * h,
                    x + 0.45 * w,
                    y + 0.18 * h,
                    x + 0.62 * w,
                    y + 0.2 * h,
                    x + 0.58 * w,
                    y + 0.6 * h,
                )
            ],
            rider,
        )
        cv2.circle(
            img,
            (round(x + 0.52 * w), round(y + 0.1 * h)),
            max(1, round(0.09 * h)),
            (130, 160, 200) if obj.cls == "cyclist" else dark,
            -1,
        )


_PALETTES = {  # sky top, sky bottom, road, ground; BGR
    "daylight": ((235, 180, 120), (250, 225, 200), (95, 95, 100), (70, 140, 80)),
    "night": ((40, 20, 10), (70, 45, 35), (38, 36, 38), (20, 35, 25)),
    "rain": ((150, 145, 140), (185, 180, 175), (80, 80, 82), (65, 105, 75)),
}


def _background(cam: _Camera, condition: str, rng) -> np.ndarray:
    """Sky gradient, ground, road and road edges: the parts that do not move with the ego car."""
    top, bottom, road, ground = _PALETTES.get(condition, _PALETTES["daylight"])
    img = np.empty((cam.height, cam.width, 3), dtype=np.float32)
    ramp = np.linspace(0.0, 1.0, cam.height)[:, None]  # [H, 1]
    img[:] = (np.array(top) * (1 - ramp) + np.array(bottom) * ramp)[:, None, :]  # [H, 1, 3] over W
    img = img.astype(np.uint8)
    horizon = round(cam.horizon_y)
    img[horizon:] = ground
    tint = rng.integers(-12, 13, size=3)

    def strip(x_from, x_to, colour):
        (u0, v0), (u1, _), (u2, v2), (u3, _) = (
            cam.project(x_from, 0.5),
            cam.project(x_to, 0.5),
            cam.project(x_to, 400.0),
            cam.project(x_from, 400.0),
        )
        cv2.fillPoly(img, [_pts(u0, v0, u1, v0, u2, v2, u3, v2)], tuple(int(c) for c in colour))

    sidewalk = np.clip(np.array(road) + 40 + tint, 0, 255)
    strip(-_ROAD_HALF_M - 2.5, _ROAD_HALF_M + 2.5, sidewalk)
    strip(-_ROAD_HALF_M, _ROAD_HALF_M, np.clip(np.array(road) + tint, 0, 255))
    for edge in (-_ROAD_HALF_M, _ROAD_HALF_M - 0.15):
        strip(edge, edge + 0.15, (200, 200, 200) if condition != "night" else (110, 110, 110))
    return img


def _draw_scenery(img, cam: _Camera, props: np.ndarray, travelled_m: float, night: bool) -> None:
    """Poles and trees beside the road (``props`` rows: side x, phase z, kind), scrolling with the ego car."""
    for x_m, z_phase, kind in props:
        z = (z_phase - travelled_m) % 90.0 + 3.0
        u, v = cam.project(x_m, z)
        s = cam.focal_px / z
        shade = 0.4 if night else 1.0
        if kind < 0.5:  # pole
            _rect(img, u - 0.1 * s, v - 5.0 * s, u + 0.1 * s, v, (shade * 150,) * 3)
        else:  # tree
            _rect(img, u - 0.15 * s, v - 2.5 * s, u + 0.15 * s, v, (shade * 40, shade * 60, shade * 90))
            cv2.circle(
                img,
                (round(u), round(v - 3.2 * s)),
                max(1, round(1.3 * s)),
                (shade * 50, shade * 120, shade * 60),
                -1,
            )


def _lane_dashes(img, cam: _Camera, travelled_m: float, night: bool) -> None:
    colour = (110, 110, 110) if night else (225, 225, 225)
    for x_m in (-_LANE_M / 2, _LANE_M / 2):
        for k in range(12):
            z0 = k * 9.0 - travelled_m % 9.0 + 1.0
            z1 = z0 + 3.0
            if z1 <= 0.5:
                continue
            z0 = max(z0, 0.5)
            (u0, v0), (u1, _), (u2, v2), (u3, _) = (
                cam.project(x_m - 0.08, z0),
                cam.project(x_m + 0.08, z0),
                cam.project(x_m + 0.08, z1),
                cam.project(x_m - 0.08, z1),
            )
            cv2.fillPoly(img, [_pts(u0, v0, u1, v0, u2, v2, u3, v2)], colour)


def _finish(img: np.ndarray, condition: str, rng) -> np.ndarray:
    """Weather and exposure effects plus sensor noise; returns uint8 BGR."""
    if condition == "rain":
        h, w = img.shape[:2]
        for _ in range(max(10, h * w // 900)):
            x, y = int(rng.integers(w)), int(rng.integers(h))
            cv2.line(img, (x, y), (x - 2, y + 8), (190, 190, 190), 1)
    out = img.astype(np.int16)
    if condition == "rain":
        out = out * 4 // 5
    elif condition == "overexposure":
        out = out * 3 // 2 + 60
    elif condition == "underexposure":
        out = out * 2 // 5
    out += rng.integers(-4, 5, size=out.shape, dtype=np.int16)
    return np.clip(out, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- expressions

_NOUNS = {
    "car": "cars",
    "truck": "trucks",
    "bus": "buses",
    "pedestrian": "pedestrians",
    "cyclist": "cyclists",
    "motorcycle": "motorcycles",
    "vehicle": "vehicles",
}
_SHORT_POSITION = {"left": "on the left", "right": "on the right", "ahead": "in front"}
_LONG_POSITION = {
    "left": "on the left side of the road",
    "right": "on the right side of the road",
    "ahead": "in front of us in our lane",
}
_SHORT_MOTION = {  # (before the noun, after the noun)
    "same-direction": ("", "moving away"),
    "oncoming": ("oncoming", ""),
    "turning-left": ("", "turning left"),
    "turning-right": ("", "turning right"),
    "stopped": ("stopped", ""),
    "walking": ("", "walking"),
    "standing": ("", "standing"),
}
_LONG_MOTION = {
    "same-direction": "driving in the same direction as us",
    "oncoming": "coming towards us",
    "turning-left": "turning to the left",
    "turning-right": "turning to the right",
    "stopped": "stopped and not moving",
    "walking": "walking",
    "standing": "standing still",
}


def sentence_attributes(sentence: str) -> frozenset[str]:
    """Which attributes besides the class an Echo-Synth sentence names: ``colour``, ``position``, ``motion``.

    Read from the same phrase tables that build the sentences, so that diagnostics can break results down
    by what a sentence asks for (``research/diagnose.py``).
    """
    text = " " + " ".join(re.findall(r"[a-z]+", sentence.lower())) + " "
    phrases = {
        "colour": COLOURS,
        "position": (*_SHORT_POSITION.values(), *_LONG_POSITION.values()),
        "motion": (*(w for pair in _SHORT_MOTION.values() for w in pair if w), *_LONG_MOTION.values()),
    }
    return frozenset(k for k, options in phrases.items() if any(f" {o} " in text for o in options))


def sentence_motion(sentence: str) -> str:
    """The movement an Echo-Synth sentence names, for evaluation breakdowns: ``turning`` (left or right),
    ``stopped``, ``oncoming``, ``same-direction``, ``walking``, ``standing``, or ``none``.

    Read from the phrase tables that build the sentences, so on other datasets it only finds those phrases.
    Turning is the one movement that lasts part of a video (an object counts as turning only while it turns).
    """
    text = " " + " ".join(re.findall(r"[a-z]+", sentence.lower())) + " "
    for label, short in _SHORT_MOTION.items():
        if any(f" {phrase} " in text for phrase in (*short, _LONG_MOTION[label]) if phrase):
            return "turning" if label.startswith("turning") else label
    return "none"


def failed_attributes(noun: str, colour: str | None, position: str | None, motion: str | None,
                      obj_cls: str, obj_colour: str, obj_position: str, obj_motion: str) -> tuple[str, ...]:
    """Which of an expression's attributes (its ``noun``, a class or ``"vehicle"``; ``None``: not named) an
    object with these attributes in one frame fails, in the order class, colour, position, motion. Empty: the
    expression refers to it."""
    wanted = {"class": obj_cls == noun or (noun == "vehicle" and obj_cls in VEHICLES),
              "colour": colour in (None, obj_colour),
              "position": position in (None, obj_position),
              "motion": motion in (None, obj_motion)}
    return tuple(name for name, ok in wanted.items() if not ok)


@dataclass(frozen=True)
class _Query:
    noun: str  # a class or "vehicle"
    colour: str | None
    position: str | None
    motion: str | None

    def matches(self, cls: str, colour: str, position: str, motion: str) -> bool:
        return not failed_attributes(self.noun, self.colour, self.position, self.motion, cls, colour, position,
                                     motion)

    def sentence(self, length: str) -> str:
        if length == "short":
            before, after = _SHORT_MOTION[self.motion] if self.motion else ("", "")
            words = [
                before,
                self.colour or "",
                _NOUNS[self.noun],
                after,
                _SHORT_POSITION[self.position] if self.position else "",
            ]
            return " ".join(w for w in words if w)
        who = "who are" if self.noun == "pedestrian" else "that are"
        clauses = [_LONG_MOTION[self.motion]] if self.motion else []
        clauses += [_LONG_POSITION[self.position]] if self.position else []
        subject = " ".join(w for w in ["the", self.colour or "", _NOUNS[self.noun]] if w)
        return f"{subject} {who} " + " ".join(clauses) if clauses else f"all the {subject[4:]} in the scene"


def _frame_attributes(obj: _Object, t: int) -> tuple[str, str, str, str]:
    return obj.cls, obj.colour, position_of(obj.x_m[t]), obj.motion[t]


def _candidate_queries(visible: list[list[tuple[_Object, np.ndarray]]]) -> list[_Query]:
    found: set[_Query] = set()
    for t, frame in enumerate(visible):
        for obj, _ in frame:
            cls, colour, position, motion = _frame_attributes(obj, t)
            for noun in (cls, "vehicle") if cls in VEHICLES else (cls,):
                for c in (colour, None):
                    for p in (position, None):
                        for m in (motion, None):
                            found.add(_Query(noun, c, p, m))
    return sorted(found, key=lambda q: (q.noun, q.colour or "", q.position or "", q.motion or ""))


def _referred(query: _Query, visible, num_frames: int) -> dict[str, list[int]]:
    return {
        str(t): sorted(o.obj_id for o, _ in visible[t] if query.matches(*_frame_attributes(o, t)))
        for t in range(num_frames)
    }


def _choose_expressions(rng, visible, num_frames: int) -> list[tuple[_Query, dict[str, list[int]]]]:
    """Pick 6-10 queries, favouring ones with distractors (same noun, not referred) and time-varying ones."""
    candidates, weights = [], []
    for query in _candidate_queries(visible):
        label = _referred(query, visible, num_frames)
        if sum(bool(ids) for ids in label.values()) < min(2, num_frames):
            continue
        referred_ever = {i for ids in label.values() for i in ids}
        noun_query = _Query(query.noun, None, None, None)
        unreferred = [
            (t, o.obj_id)
            for t in range(num_frames)
            for o, _ in visible[t]
            if noun_query.matches(*_frame_attributes(o, t)) and o.obj_id not in label[str(t)]
        ]
        filters = sum(a is not None for a in (query.colour, query.position, query.motion))
        weight = (0.3 if filters == 0 else 0.7 if filters == 3 else 1.0) * (3.0 if unreferred else 1.0)
        weight *= 2.0 if any(obj_id in referred_ever for _, obj_id in unreferred) else 1.0  # time-varying
        weight *= 1.0 + 0.75 * (len(referred_ever) - 1)  # multi-object referring
        candidates.append((query, label))
        weights.append(weight)
    count = min(len(candidates), int(rng.integers(6, 11)))
    if count == 0:
        return []
    p = np.array(weights) / np.sum(weights)
    picked = rng.choice(len(candidates), size=count, replace=False, p=p)
    return [candidates[i] for i in sorted(picked)]


def _slug(text: str, max_chars: int = 60) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:max_chars].rstrip("-")


# ----------------------------------------------------------------------------- generation


def _render_video(rng, num_frames: int, size_hw: tuple[int, int]):
    """Sample and draw one video.

    Returns ``(condition, objects, frames, visible)``: ``frames[t]`` is a ``[H, W, 3]`` uint8 BGR image and
    ``visible[t]`` lists ``(object, clipped box [x0, y0, w, h] in pixels)`` for the objects in view.
    """
    height, width = size_hw
    condition = CONDITIONS[rng.integers(len(CONDITIONS))]
    cam = _Camera(
        height,
        width,
        focal_px=0.9 * width,
        cx=width * (0.5 + rng.uniform(-0.04, 0.04)),
        horizon_y=height * rng.uniform(0.38, 0.46),
    )
    ego_speed = 0.0 if rng.random() < 0.25 else rng.uniform(3.0, 9.0)
    # A few colours per video, so that several objects share a colour and sentences refer to groups.
    palette = list(rng.choice(COLOURS, size=int(rng.integers(2, 5)), replace=False))
    num_objects = int(rng.integers(4, 11))
    objects: list[_Object] = []
    for _ in range(200):  # keep objects that are visible on at least two frames
        if len(objects) >= num_objects:
            break
        obj = _sample_object(rng, len(objects) + 1, num_frames, ego_speed, palette)
        boxes = [_box_px(obj, t, cam) for t in range(num_frames)]
        if sum(b is not None and _clip_box(b, cam) is not None for b in boxes) >= min(2, num_frames):
            objects.append(obj)
    side = rng.choice([-1.0, 1.0], size=10)
    props = np.stack(
        [
            side * rng.uniform(_ROAD_HALF_M + 3.0, _ROAD_HALF_M + 9.0, 10),
            rng.uniform(0.0, 90.0, 10),
            rng.random(10),
        ],
        axis=1,
    )  # [10, 3] fmt: skip
    background = _background(cam, condition, rng)
    night = condition == "night"
    frames, visible = [], []
    for t in range(num_frames):
        travelled_m = ego_speed * t / _FPS
        img = background.copy()
        _lane_dashes(img, cam, travelled_m, night)
        _draw_scenery(img, cam, props, travelled_m, night)
        in_view = []
        for obj in sorted(objects, key=lambda o: -o.z_m[t]):  # far to near: near objects occlude
            box = _box_px(obj, t, cam)
            clipped = None if box is None else _clip_box(box, cam)
            if clipped is not None:
                _draw_object(img, obj, box, t, night)
                in_view.append((obj, clipped))
        frames.append(_finish(img, condition, rng))
        visible.append(sorted(in_view, key=lambda item: item[0].obj_id))
    return condition, objects, frames, visible


def render_frames(num_videos: int, frames_per_video: int, size_hw: tuple[int, int], seed: int = 0,
                  span: int = 40) -> list[np.ndarray]:
    """Frames of ``num_videos`` Echo-Synth scenes drawn as :func:`generate` draws them (no speech, nothing
    written): from each scene of ``span`` frames, ``frames_per_video`` evenly spaced ones, as RGB uint8
    ``[H, W, 3]``. The calibration frames of a static int8 backbone (``export.quantize.calibration_images``)."""
    if num_videos < 1 or not 1 <= frames_per_video <= span:
        raise ValueError(f"need num_videos >= 1 and 1 <= frames_per_video <= span, got {num_videos}, "
                         f"{frames_per_video}, {span}")
    keep = np.linspace(0, span - 1, frames_per_video).round().astype(int)
    out = []
    for child in np.random.SeedSequence(seed).spawn(num_videos):
        _, _, frames, _ = _render_video(np.random.default_rng(child), span, size_hw)
        out.extend(np.ascontiguousarray(frames[t][..., ::-1]) for t in keep)  # BGR -> RGB
    return out


def _write_attributes(out: Path, video: str, objects: list[_Object], num_frames: int) -> None:
    """The colour and per-frame motion and position of every object of ``video`` (module docstring)."""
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
        _, objects, _, _ = _render_video(np.random.default_rng(child), num_frames, size_hw)
        _write_attributes(out, f"{i:04d}", objects, num_frames)
    return num_videos


def _validate(num_videos, num_frames, size_hw, voices, speeds, snr_db, test_fraction) -> None:
    if num_videos < 1:
        raise ValueError(f"num_videos: expected >= 1, got {num_videos}")
    if num_frames < 2:
        raise ValueError(f"num_frames: expected >= 2, got {num_frames}")
    if len(size_hw) != 2 or min(size_hw) < 32:
        raise ValueError(f"size_hw: expected (height, width) with both >= 32, got {size_hw}")
    if not voices:
        raise ValueError("voices: expected at least one espeak-ng voice name")
    if not speeds or any(not 0.5 <= s <= 1.5 for s in speeds):
        raise ValueError(f"speeds: expected a non-empty list of factors in 0.5..1.5, got {speeds}")
    if not snr_db:
        raise ValueError("snr_db: expected a non-empty list of SNRs in dB (None = clean)")
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction: expected a value in [0, 1), got {test_fraction}")


def generate(
    out_dir: str | Path,
    num_videos: int,
    num_frames: int,
    seed: int,
    voices: list[str],
    speeds: list[float],
    snr_db: list[float | None],
    size_hw: tuple[int, int] = (224, 384),
    test_fraction: float = 0.25,
    progress: bool = True,
    renditions: int = 1,
) -> dict:
    """Write an Echo-Synth benchmark to ``out_dir`` (layout in the module docstring); returns a summary.

    The same arguments give byte-identical files: video ``i`` draws from its own ``SeedSequence(seed)``
    child, so it does not depend on how many videos are generated.
    """
    size_hw = tuple(int(s) for s in size_hw)
    _validate(num_videos, num_frames, size_hw, voices, speeds, snr_db, test_fraction)
    if not isinstance(renditions, int) or renditions < 1:
        raise ValueError(f"renditions: expected a positive integer, got {renditions!r}")
    for voice in voices:  # fail before rendering anything
        synthesize("test", voice)
    started = time.perf_counter()
    out = Path(out_dir)
    names = [f"{i:04d}" for i in range(num_videos)]
    num_test = min(max(1, round(test_fraction * num_videos)), max(1, num_videos - 1))
    order = np.random.default_rng([seed, num_videos]).permutation(num_videos)
    test = sorted(names[i] for i in order[:num_test])
    train = [n for n in names if n not in test]
    rows: dict[str, list[str]] = {"train": [], "test": []}
    num_files = num_expressions = 0
    children = np.random.SeedSequence(seed).spawn(num_videos)
    for video, child in tqdm(list(zip(names, children)), desc="echo-synth", disable=not progress):
        rng = np.random.default_rng(child)
        extra_rng = np.random.default_rng(child.spawn(1)[0])  # renditions 2..K: rng's draws stay as for K=1
        condition, objects, frames, visible = _render_video(rng, num_frames, size_hw)
        _write_attributes(out, video, objects, num_frames)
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
        num_files += 2 * num_frames
        expression_dir, audio_dir = out / "expression" / video, out / "audio-expression" / video
        expression_dir.mkdir(parents=True, exist_ok=True)
        audio_dir.mkdir(parents=True, exist_ok=True)
        for index, (query, label) in enumerate(_choose_expressions(rng, visible, num_frames)):
            length = "short" if rng.random() < 0.5 else "long"
            sentence = query.sentence(length)
            for rendition in range(renditions):
                draw = rng if rendition == 0 else extra_rng
                voice = voices[draw.integers(len(voices))]
                speed = float(speeds[draw.integers(len(speeds))])
                snr = snr_db[draw.integers(len(snr_db))]
                waveform_16k = synthesize(sentence, voice, speed)
                noise_kind = NOISE_KINDS[draw.integers(len(NOISE_KINDS))]
                waveform_16k = add_noise(waveform_16k, snr, draw, kind=noise_kind)
                peak = float(np.max(np.abs(waveform_16k)))
                if peak > 0.99:
                    waveform_16k = waveform_16k * (0.99 / peak)
                name = f"{index:02d}-{_slug(query.sentence('short'))}" + (f"-r{rendition}" if rendition else "")
                sf.write(str(audio_dir / f"{name}.wav"), waveform_16k, SAMPLE_RATE_HZ, subtype="PCM_16")
                record = {
                    "label": label,
                    "ignore": [],
                    "video_name": video,
                    "sentence": sentence,
                    "voice": voice,
                    "gender": voice_gender(voice),
                    "speed": speed,
                    "snr_db": snr,
                    "condition": condition,
                    "length": length,
                    "attributes": {
                        "class": query.noun,
                        "colour": query.colour,
                        "position": query.position,
                        "motion": query.motion,
                    },
                }
                (expression_dir / f"{name}.json").write_text(json.dumps(record, indent=1) + "\n")
                rows["test" if video in test else "train"].append(f"{video}+{name}")
                num_files += 2
                num_expressions += 1
    for split, split_rows in rows.items():
        (out / f"seqmap-{split}.txt").write_text("name\n" + "".join(f"{r}\n" for r in split_rows))
    generator = {
        "num_videos": num_videos,
        "num_frames": num_frames,
        "seed": seed,
        "voices": list(voices),
        "speeds": [float(s) for s in speeds],
        "snr_db": list(snr_db),
        "size_hw": list(size_hw),
        "test_fraction": test_fraction,
        **({"renditions": renditions} if renditions > 1 else {}),  # K=1 datasets stay as they were
    }
    split_info = {
        "train": train,
        "test": test,
        "size_hw": list(size_hw),
        "classes": list(CLASSES),
        "colours": list(COLOURS),
        "generator": generator,
    }
    (out / "split.json").write_text(json.dumps(split_info, indent=1) + "\n")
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
    summary = generate(
        args.out,
        args.videos,
        args.frames,
        args.seed,
        voices=[v.strip() for v in args.voices.split(",") if v.strip()],
        speeds=[float(s) for s in args.speeds.split(",") if s.strip()],
        snr_db=[_parse_snr(s) for s in args.snr_db.split(",") if s.strip()],
        size_hw=(int(match.group(1)), int(match.group(2))),
        test_fraction=args.test_fraction,
        renditions=args.renditions,
    )
    print(
        f"Echo-Synth written to {summary['out_dir']}: {summary['videos']} videos "
        f"({len(summary['train'])} train, {len(summary['test'])} test), {summary['frames']} frames, "
        f"{summary['expressions']} expressions, {summary['files']} files in {summary['seconds']:.1f} s"
    )
