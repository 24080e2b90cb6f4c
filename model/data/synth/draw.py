"""Drawing Echo-Synth's frames: the road and its scenery in perspective, the objects' silhouettes, weather.

:func:`render_video` samples a scene (``scenes.sample_scene``) and draws every frame of it, far objects first
so that near ones occlude them; :func:`render_frames` draws frames without writing anything (the calibration
frames of a static int8 backbone).
"""

from __future__ import annotations

import cv2
import numpy as np

from model.data.synth.scenes import FPS, LANE_M, ROAD_HALF_M, Camera, SceneObject, box_px, clip_box, sample_scene

_COLOUR_BGR = {
    "red": (35, 35, 200),
    "black": (28, 25, 25),
    "blue": (200, 70, 30),
    "gray": (128, 128, 128),
    "yellow": (30, 205, 235),
    "white": (240, 240, 240),
}
_GLASS, _DARK = (70, 60, 50), (30, 30, 40)
_SKIN = (130, 160, 200)
_PALETTES = {  # sky top, sky bottom, road, ground; BGR
    "daylight": ((235, 180, 120), (250, 225, 200), (95, 95, 100), (70, 140, 80)),
    "night": ((40, 20, 10), (70, 45, 35), (38, 36, 38), (20, 35, 25)),
    "rain": ((150, 145, 140), (185, 180, 175), (80, 80, 82), (65, 105, 75)),
}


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


# ----------------------------------------------------------------------------- objects
# Each draws one object's silhouette into its unclipped box ``(x, y, w, h)`` (pixels) in its body colour.


def _draw_car(img, obj: SceneObject, box, body, t: int, night: bool) -> None:
    x, y, w, h = box
    _wheels(img, x, y, w, h, 0.78)
    _rect(img, x, y + 0.42 * h, x + w, y + 0.86 * h, body)
    cv2.fillPoly(img, [_pts(x + 0.12 * w, y + 0.45 * h, x + 0.24 * w, y, x + 0.76 * w, y, x + 0.88 * w, y + 0.45 * h)],
                 body)
    cv2.fillPoly(img, [_pts(x + 0.2 * w, y + 0.42 * h, x + 0.29 * w, y + 0.1 * h, x + 0.71 * w, y + 0.1 * h,
                            x + 0.8 * w, y + 0.42 * h)], _GLASS)
    _lights(img, x, y, w, h, obj.facing, 0.55, night)


def _draw_truck(img, obj: SceneObject, box, body, t: int, night: bool) -> None:
    x, y, w, h = box
    _wheels(img, x, y, w, h, 0.86)
    _rect(img, x, y, x + w, y + 0.88 * h, body)
    if obj.facing == "front":  # cab with windshield under the cargo box
        _rect(img, x + 0.12 * w, y + 0.42 * h, x + 0.88 * w, y + 0.6 * h, _GLASS)
        _rect(img, x + 0.25 * w, y + 0.7 * h, x + 0.75 * w, y + 0.84 * h, _DARK)
    else:  # cargo doors
        _rect(img, x + 0.49 * w, y + 0.04 * h, x + 0.51 * w, y + 0.84 * h, _DARK)
        _rect(img, x, y + 0.84 * h, x + w, y + 0.9 * h, _DARK)
    _lights(img, x, y, w, h, obj.facing, 0.8, night)


def _draw_bus(img, obj: SceneObject, box, body, t: int, night: bool) -> None:
    x, y, w, h = box
    _wheels(img, x, y, w, h, 0.88)
    _rect(img, x, y, x + w, y + 0.92 * h, body)
    _rect(img, x + 0.06 * w, y + 0.14 * h, x + 0.94 * w, y + 0.55 * h, _GLASS)
    _rect(img, x + 0.2 * w, y + 0.03 * h, x + 0.8 * w, y + 0.1 * h, (20, 140, 250))  # route sign
    _lights(img, x, y, w, h, obj.facing, 0.78, night)


def _draw_pedestrian(img, obj: SceneObject, box, body, t: int, night: bool) -> None:
    x, y, w, h = box
    swing = 0.12 * w * np.sin(0.9 * t) if obj.motion[t] == "walking" else 0.0
    _rect(img, x + 0.22 * w + swing, y + 0.55 * h, x + 0.45 * w + swing, y + h, _DARK)
    _rect(img, x + 0.55 * w - swing, y + 0.55 * h, x + 0.78 * w - swing, y + h, _DARK)
    _rect(img, x + 0.1 * w, y + 0.17 * h, x + 0.9 * w, y + 0.58 * h, body)
    cv2.circle(img, (round(x + 0.5 * w), round(y + 0.09 * h)), max(1, round(0.09 * h)), _SKIN, -1)


def _draw_two_wheeler(img, obj: SceneObject, box, body, t: int, night: bool) -> None:
    """A cyclist or a motorcycle, in side view."""
    x, y, w, h = box
    cyclist = obj.cls == "cyclist"
    thick = max(1, round(0.05 * h)) if cyclist else -1
    r = max(1, round(0.2 * h))
    for cx in (x + 0.2 * w, x + 0.8 * w):
        cv2.circle(img, (round(cx), round(y + h - r)), r, (25, 25, 25), thick)
    if cyclist:
        cv2.line(img, (round(x + 0.2 * w), round(y + h - r)), (round(x + 0.8 * w), round(y + h - r)), (90, 90, 90),
                 max(1, round(0.04 * h)))
        rider = body
    else:
        cv2.fillPoly(img, [_pts(x + 0.25 * w, y + 0.62 * h, x + 0.4 * w, y + 0.45 * h, x + 0.72 * w, y + 0.45 * h,
                                x + 0.82 * w, y + 0.68 * h)], body)
        rider = _DARK
    cv2.fillPoly(img, [_pts(x + 0.38 * w, y + 0.6 * h, x + 0.45 * w, y + 0.18 * h, x + 0.62 * w, y + 0.2 * h,
                            x + 0.58 * w, y + 0.6 * h)], rider)
    cv2.circle(img, (round(x + 0.52 * w), round(y + 0.1 * h)), max(1, round(0.09 * h)), _SKIN if cyclist else _DARK,
               -1)


_DRAWERS = {"car": _draw_car, "truck": _draw_truck, "bus": _draw_bus, "pedestrian": _draw_pedestrian,
            "cyclist": _draw_two_wheeler, "motorcycle": _draw_two_wheeler}


def draw_object(img, obj: SceneObject, box: np.ndarray, t: int, night: bool) -> None:
    """``obj`` at frame ``t`` into its unclipped pixel ``box`` ``[x0, y0, w, h]``; dimmed at night."""
    body = tuple(float(c) * (0.6 if night else 1.0) for c in _COLOUR_BGR[obj.colour])
    _DRAWERS[obj.cls](img, obj, tuple(box), body, t, night)


# ----------------------------------------------------------------------------- road, scenery, weather


def _background(cam: Camera, condition: str, rng) -> np.ndarray:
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
    strip(-ROAD_HALF_M - 2.5, ROAD_HALF_M + 2.5, sidewalk)
    strip(-ROAD_HALF_M, ROAD_HALF_M, np.clip(np.array(road) + tint, 0, 255))
    for edge in (-ROAD_HALF_M, ROAD_HALF_M - 0.15):
        strip(edge, edge + 0.15, (200, 200, 200) if condition != "night" else (110, 110, 110))
    return img


def _draw_scenery(img, cam: Camera, props: np.ndarray, travelled_m: float, night: bool) -> None:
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
            cv2.circle(img, (round(u), round(v - 3.2 * s)), max(1, round(1.3 * s)),
                       (shade * 50, shade * 120, shade * 60), -1)


def _lane_dashes(img, cam: Camera, travelled_m: float, night: bool) -> None:
    colour = (110, 110, 110) if night else (225, 225, 225)
    for x_m in (-LANE_M / 2, LANE_M / 2):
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


# ----------------------------------------------------------------------------- videos


def render_video(rng, num_frames: int, size_hw: tuple[int, int]):
    """Sample and draw one video.

    Returns ``(condition, objects, frames, visible)``: ``frames[t]`` is a ``[H, W, 3]`` uint8 BGR image and
    ``visible[t]`` lists ``(object, clipped box [x0, y0, w, h] in pixels)`` for the objects in view.
    """
    scene = sample_scene(rng, num_frames, size_hw)
    cam = scene.camera
    background = _background(cam, scene.condition, rng)
    night = scene.condition == "night"
    frames, visible = [], []
    for t in range(num_frames):
        travelled_m = scene.ego_speed * t / FPS
        img = background.copy()
        _lane_dashes(img, cam, travelled_m, night)
        _draw_scenery(img, cam, scene.props, travelled_m, night)
        in_view = []
        for obj in sorted(scene.objects, key=lambda o: -o.z_m[t]):  # far to near: near objects occlude
            box = box_px(obj, t, cam)
            clipped = None if box is None else clip_box(box, cam)
            if clipped is not None:
                draw_object(img, obj, box, t, night)
                in_view.append((obj, clipped))
        frames.append(_finish(img, scene.condition, rng))
        visible.append(sorted(in_view, key=lambda item: item[0].obj_id))
    return scene.condition, scene.objects, frames, visible


def render_frames(num_videos: int, frames_per_video: int, size_hw: tuple[int, int], seed: int = 0,
                  span: int = 40) -> list[np.ndarray]:
    """Frames of ``num_videos`` Echo-Synth scenes drawn as ``generate`` draws them (no speech, nothing
    written): from each scene of ``span`` frames, ``frames_per_video`` evenly spaced ones, as RGB uint8
    ``[H, W, 3]``. The calibration frames of a static int8 backbone (``export.quantize.calibration_images``)."""
    if num_videos < 1 or not 1 <= frames_per_video <= span:
        raise ValueError(f"need num_videos >= 1 and 1 <= frames_per_video <= span, got {num_videos}, "
                         f"{frames_per_video}, {span}")
    keep = np.linspace(0, span - 1, frames_per_video).round().astype(int)
    out = []
    for child in np.random.SeedSequence(seed).spawn(num_videos):
        _, _, frames, _ = render_video(np.random.default_rng(child), span, size_hw)
        out.extend(np.ascontiguousarray(frames[t][..., ::-1]) for t in keep)  # BGR -> RGB
    return out
