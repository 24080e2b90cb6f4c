"""Echo-Synth's world: a dash-cam camera over a three-lane road and the objects that move on it.

A pin-hole camera at height ``CAMERA_HEIGHT_M`` looks along the road; a ground point at lateral offset X and
depth Z (metres) projects to ``u = cx + f X / Z``, ``v = horizon + f h / Z``. Objects move in world
coordinates while the ego car drives at its own speed, so parked objects approach, vehicles ahead recede and
oncoming ones grow. Each object's movement is labelled per frame (``turning-*`` only while its lateral drift
lasts) and its position by the lane it is in (:func:`position_of`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The benchmark's attribute vocabularies are the attribute files' (re-exported by the package: synth.MOTIONS etc.).
from model.data.layouts import ATTRIBUTE_COLOURS as COLOURS

CLASSES = ("car", "truck", "bus", "pedestrian", "cyclist", "motorcycle")
CONDITIONS = ("daylight", "night", "rain", "overexposure", "underexposure")
VEHICLES = ("car", "truck", "bus")  # what "vehicles" refers to

_SIZE_M = {  # (width, height) of the silhouette
    "car": (1.8, 1.5),
    "truck": (2.5, 3.6),
    "bus": (2.6, 3.0),
    "pedestrian": (0.6, 1.75),
    "cyclist": (1.7, 1.8),
    "motorcycle": (2.0, 1.5),
}
_CLASS_WEIGHTS = np.array([0.36, 0.11, 0.09, 0.2, 0.12, 0.12])
CAMERA_HEIGHT_M = 1.5
LANE_M = 3.5
ROAD_HALF_M = 1.5 * LANE_M
FPS = 10.0
_MIN_BOX_PX = 4.0
_MIN_DEPTH_M = 2.0


@dataclass
class SceneObject:
    """One object's world-space trajectory: ``x_m``/``z_m`` relative to the camera, ``[F]`` each."""

    obj_id: int
    cls: str
    colour: str
    x_m: np.ndarray
    z_m: np.ndarray
    motion: list[str]  # per frame
    facing: str  # "rear", "front" or "side"


@dataclass
class Camera:
    """The pin-hole camera of one video (pixels; the horizon row and the principal column vary per video)."""

    height: int
    width: int
    focal_px: float
    cx: float
    horizon_y: float

    def project(self, x_m, z_m):
        """Pixel ``(u, v)`` of the ground point at lateral offset ``x_m`` and depth ``z_m``."""
        return self.cx + self.focal_px * x_m / z_m, self.horizon_y + self.focal_px * CAMERA_HEIGHT_M / z_m


@dataclass
class Scene:
    """What one video shows: its condition, camera, ego speed (m/s), objects and roadside props (rows: side x,
    phase z, kind; see ``draw.draw_scenery``)."""

    condition: str
    camera: Camera
    ego_speed: float
    objects: list[SceneObject]
    props: np.ndarray  # [10, 3]


def position_of(x_m: float) -> str:
    """Lane-relative position: the ego lane is "ahead", lanes and roadside beyond it "left"/"right"."""
    if x_m < -LANE_M / 2:
        return "left"
    return "right" if x_m > LANE_M / 2 else "ahead"


def _pedestrian_start(rng, side: float, vx: np.ndarray, vz: np.ndarray) -> tuple[float, float, str]:
    """A pedestrian crossing, walking along the sidewalk or standing: its start ``(x0, z0, facing)``; fills the
    world velocities ``vx``, ``vz`` in place."""
    behaviour = rng.choice(["crossing", "sidewalk", "standing"], p=[0.45, 0.25, 0.3])
    z0 = rng.uniform(7.0, 35.0)
    if behaviour == "crossing":
        x0 = side * rng.uniform(3.0, 8.0)
        vx[:] = -side * rng.uniform(1.0, 1.8)
    else:
        x0 = side * rng.uniform(ROAD_HALF_M + 0.5, ROAD_HALF_M + 3.0)
        vz[:] = rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 1.6) if behaviour == "sidewalk" else 0.0
    return x0, z0, "front"


def _vehicle_start(rng, cls: str, side: float, ego_speed: float, vx: np.ndarray, vz: np.ndarray):
    """A vehicle, cyclist or motorcycle driving ahead, oncoming, parked, turning (a lateral drift during part of
    the video) or stopping (braking to a halt): its start ``(x0, z0, facing)``; fills ``vx``, ``vz`` in place."""
    num_frames = len(vx)
    dt = 1.0 / FPS
    options, probs = ["same", "oncoming", "parked", "turning", "stopping"], [0.3, 0.25, 0.15, 0.2, 0.1]
    behaviour = rng.choice(options, p=probs)
    if behaviour == "turning":
        base = rng.choice(["same", "oncoming"], p=[0.6, 0.4])
    else:
        base = "same" if behaviour == "stopping" else behaviour
    if base == "same":
        x0 = rng.choice([-LANE_M, 0.0, LANE_M]) if cls != "cyclist" else side * (ROAD_HALF_M - 0.6)
        z0 = rng.uniform(8.0, 45.0)
        vz[:] = ego_speed + rng.uniform(0.5, 4.0)
        facing = "rear"
    elif base == "oncoming":
        x0 = -LANE_M if cls != "cyclist" else -(ROAD_HALF_M - 0.6)
        z0 = rng.uniform(20.0, 55.0)
        vz[:] = -rng.uniform(5.0, 12.0) if cls != "cyclist" else -rng.uniform(3.0, 6.0)
        facing = "front"
    else:  # parked at the roadside
        x0 = side * rng.uniform(ROAD_HALF_M + 0.8, ROAD_HALF_M + 2.0)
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
    return x0, z0, facing


def _motion_labels(cls: str, vx: np.ndarray, vz: np.ndarray) -> list[str]:
    """The movement of every frame, from the world velocities (m/s)."""
    if cls == "pedestrian":
        return ["walking" if abs(vx[t]) + abs(vz[t]) > 0.3 else "standing" for t in range(len(vx))]
    motion = []
    for t in range(len(vx)):
        if abs(vx[t]) > 0.5:
            motion.append("turning-left" if vx[t] < 0 else "turning-right")
        elif abs(vz[t]) < 0.3:
            motion.append("stopped")
        else:
            motion.append("same-direction" if vz[t] > 0 else "oncoming")
    return motion


def sample_object(rng, obj_id: int, num_frames: int, ego_speed: float, palette: list[str]) -> SceneObject:
    """Draw a class, a colour from ``palette`` and a behaviour; integrate the trajectory over the frames."""
    cls = CLASSES[rng.choice(len(CLASSES), p=_CLASS_WEIGHTS)]
    colour = str(palette[rng.integers(len(palette))])
    dt = 1.0 / FPS
    vx, vz = np.zeros(num_frames), np.zeros(num_frames)  # world velocities, m/s
    side = rng.choice([-1.0, 1.0])
    if cls == "pedestrian":
        x0, z0, facing = _pedestrian_start(rng, side, vx, vz)
    else:
        x0, z0, facing = _vehicle_start(rng, cls, side, ego_speed, vx, vz)
    x_m = x0 + np.concatenate([[0.0], np.cumsum(vx[:-1] * dt)])
    z_m = z0 + np.concatenate([[0.0], np.cumsum((vz[:-1] - ego_speed) * dt)])
    return SceneObject(obj_id, cls, colour, x_m, z_m, _motion_labels(cls, vx, vz), str(facing))


def box_px(obj: SceneObject, t: int, cam: Camera) -> np.ndarray | None:
    """Unclipped ``[x0, y0, w, h]`` in pixels at frame ``t``, or None when behind the near plane."""
    z = obj.z_m[t]
    if z < _MIN_DEPTH_M:
        return None
    u, v = cam.project(obj.x_m[t], z)
    w_m, h_m = _SIZE_M[obj.cls]
    w, h = cam.focal_px * w_m / z, cam.focal_px * h_m / z
    return np.array([u - w / 2, v - h, w, h])


def clip_box(box: np.ndarray, cam: Camera) -> np.ndarray | None:
    """``box`` clipped to the frame, or None when less than a few pixels of it are left in view."""
    x0, y0 = max(box[0], 0.0), max(box[1], 0.0)
    x1, y1 = min(box[0] + box[2], cam.width), min(box[1] + box[3], cam.height)
    if x1 - x0 < _MIN_BOX_PX or y1 - y0 < _MIN_BOX_PX:
        return None
    return np.array([x0, y0, x1 - x0, y1 - y0])


def sample_scene(rng, num_frames: int, size_hw: tuple[int, int]) -> Scene:
    """Draw a video's condition, camera, ego speed, 4-10 objects visible on at least two frames (colours from a
    palette of a few, so that several objects share a colour and sentences refer to groups) and its props."""
    height, width = size_hw
    condition = CONDITIONS[rng.integers(len(CONDITIONS))]
    cam = Camera(
        height,
        width,
        focal_px=0.9 * width,
        cx=width * (0.5 + rng.uniform(-0.04, 0.04)),
        horizon_y=height * rng.uniform(0.38, 0.46),
    )
    ego_speed = 0.0 if rng.random() < 0.25 else rng.uniform(3.0, 9.0)
    palette = list(rng.choice(COLOURS, size=int(rng.integers(2, 5)), replace=False))
    num_objects = int(rng.integers(4, 11))
    objects: list[SceneObject] = []
    for _ in range(200):  # keep objects that are visible on at least two frames
        if len(objects) >= num_objects:
            break
        obj = sample_object(rng, len(objects) + 1, num_frames, ego_speed, palette)
        boxes = [box_px(obj, t, cam) for t in range(num_frames)]
        if sum(b is not None and clip_box(b, cam) is not None for b in boxes) >= min(2, num_frames):
            objects.append(obj)
    side = rng.choice([-1.0, 1.0], size=10)
    props = np.stack(
        [side * rng.uniform(ROAD_HALF_M + 3.0, ROAD_HALF_M + 9.0, 10), rng.uniform(0.0, 90.0, 10), rng.random(10)],
        axis=1,
    )  # [10, 3]
    return Scene(condition, cam, ego_speed, objects, props)
