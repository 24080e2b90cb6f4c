"""Track lifecycle at inference: which queries become, stay and stop being tracks. Torch-free.

The PyTorch evaluation (``model/evaluation/inference.py``) and the ONNX engine (``echotrack/engine.py``) both run
this one class, so for the same decoder outputs they give the same tracks (ARCHITECTURE.md, invariant 2).

Rules (paper Sec. 5.2; MOTR's runtime tracker, as in the reference code):

- a detect query whose class score is ``>= det_threshold`` is born as a new track with a fresh ID;
- optionally (``referred_det_threshold``; off, MOTR's rule, by default) so is a detect query whose class
  score is ``>= referred_det_threshold`` (lower than ``det_threshold``) when its own refer score is ``>=
  referred_det_refer``: an object the sentence clearly names is tracked on weaker evidence that it is an
  object at all. Echo-Synth's small and distant objects are found by the detect queries with class scores
  well under the birth threshold while the refer head already picks them out;
- a live track whose class score falls below ``keep_threshold`` counts a miss; after
  ``miss_tolerance_frames`` consecutive misses it ends; a score at or above it resets the count;
- a track is *reported* for a frame when its class score is ``> report_threshold`` (by default the
  ``det_threshold``, as in MOTR) and its refer score ``> refer_threshold`` (the paper's 0.7 / 0.5): the
  referred objects of that frame. A ``report_threshold`` between ``keep_threshold`` and ``det_threshold``
  is a hysteresis: an object must score ``det_threshold`` to be born but, once tracked, is reported down to
  ``report_threshold``.
- optionally (``refer_momentum > 0``; 0, the paper's rule, by default) the refer score that decides is
  the track's exponential moving average ``s_t = m s_(t-1) + (1 - m) r_t``, started at the birth
  frame's ``r``: one frame's doubt about a tracked object no longer flips it out of the referred set,
  while a change that lasts (a car that starts turning) still does, after about ``1 / (1 - m)`` frames.
- optionally (``report_overlap_iou < 1``; off, the paper's rule, by default) a reported track whose box
  overlaps an older reported track's box of the same frame by IoU ``> report_overlap_iou`` is dropped from
  that frame's report: two track queries that follow one object (a detect query born on an object already
  tracked, or a track drifted onto its neighbour) are reported once, under the older ID. Both tracks
  live on; only the report changes.

Track queries of every live track (referred or not) are carried to the next frame, so an object
keeps its ID when the sentence starts or stops applying to it (a car that starts turning left).

The reporting rule (the last two points) is ``ReferFilter``. It never changes which tracks live, so the
decoder's inputs do not depend on it: every frame's ``LifecycleStep.observations`` (each live track's
class score, raw refer score and box) replayed through another ``ReferFilter`` gives exactly what a run
with that filter's settings reports (``scripts/tune_thresholds.py`` tunes it that way, one model pass per
birth threshold).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from echotrack.config import TrackerConfig


class TrackState(Enum):
    ACTIVE = "active"  # seen this frame
    LOST = "lost"  # missed this frame, still carried
    ENDED = "ended"


@dataclass
class Track:
    track_id: int
    state: TrackState
    misses: int = 0
    age_frames: int = 0
    refer_score: float = 0.0  # the refer score that decides (smoothed when refer_momentum > 0)


@dataclass
class ReferredTrack:
    """One referred object in one frame."""

    track_id: int
    box_cxcywh: np.ndarray  # normalised to the frame, shape [4]
    score: float  # class score
    refer_score: float  # the score that decided (the track's moving average when refer_momentum > 0)


@dataclass
class TrackObservation:
    """One live track in one frame, before the reporting rule: what ``ReferFilter`` decides on."""

    track_id: int
    box_cxcywh: np.ndarray  # normalised to the frame, shape [4]
    score: float  # class score
    refer_raw: float  # this frame's refer probability (not smoothed)
    born: bool  # born this frame (starts the moving average)


class ReferFilter:
    """Which live tracks are reported as referred in a frame (the paper's Sec. 5.2 output rule).

    A track is reported when its class score is ``> report_threshold`` and its refer score ``>
    refer_threshold``; with ``refer_momentum = m > 0`` that refer score is the track's moving average
    ``s_t = m s_(t-1) + (1 - m) r_t``, started at the birth frame's ``r``. The averages of tracks that are
    no longer observed are dropped. With ``report_overlap_iou < 1``, of the tracks that pass, one whose box
    overlaps an older one's (a smaller ID: IDs count up) by IoU ``> report_overlap_iou`` is not reported.
    """

    def __init__(self, report_threshold: float = 0.7, refer_threshold: float = 0.5,
                 refer_momentum: float = 0.0, report_overlap_iou: float = 1.0) -> None:
        # TrackerConfig's checks of these settings; a filter has no keep threshold to stay above
        TrackerConfig(keep_threshold=0.0, report_threshold=report_threshold, refer_threshold=refer_threshold,
                      refer_momentum=refer_momentum, report_overlap_iou=report_overlap_iou).validate("ReferFilter")
        self.report_threshold = report_threshold
        self.refer_threshold = refer_threshold
        self.refer_momentum = refer_momentum
        self.report_overlap_iou = report_overlap_iou
        self._smoothed: dict[int, float] = {}

    def __call__(self, observations: list[TrackObservation]) -> list[ReferredTrack]:
        momentum = self.refer_momentum
        smoothed: dict[int, float] = {}
        referred = []
        for obs in observations:
            previous = self._smoothed.get(obs.track_id)
            s = obs.refer_raw if obs.born or previous is None else momentum * previous + (1 - momentum) * obs.refer_raw
            smoothed[obs.track_id] = s
            if obs.score > self.report_threshold and s > self.refer_threshold:
                referred.append(ReferredTrack(obs.track_id, obs.box_cxcywh.copy(), obs.score, s))
        self._smoothed = smoothed
        if self.report_overlap_iou < 1.0 and len(referred) > 1:
            referred = _drop_overlapping(referred, self.report_overlap_iou)
        return referred

    def smoothed(self, track_id: int) -> float:
        """The refer score that decided for ``track_id`` in the last frame (0 if it was not observed)."""
        return self._smoothed.get(track_id, 0.0)


def _drop_overlapping(referred: list[ReferredTrack], max_iou: float) -> list[ReferredTrack]:
    """``referred`` (in its order) without each track whose box overlaps an older kept one's by IoU > ``max_iou``."""
    boxes = np.stack([r.box_cxcywh for r in referred])
    iou = iou_matrix(boxes, boxes)
    kept: list[int] = []
    for i in sorted(range(len(referred)), key=lambda k: referred[k].track_id):  # oldest first
        if all(iou[i, j] <= max_iou for j in kept):
            kept.append(i)
    return [referred[i] for i in sorted(kept)]


def iou_matrix(a_cxcywh: np.ndarray, b_cxcywh: np.ndarray) -> np.ndarray:
    """``[A, B]`` IoU of normalised ``cxcywh`` boxes."""
    a, b = box_cxcywh_to_xyxy_px(a_cxcywh, (1, 1)), box_cxcywh_to_xyxy_px(b_cxcywh, (1, 1))
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area_a = np.prod(a[:, 2:] - a[:, :2], axis=1)
    area_b = np.prod(b[:, 2:] - b[:, :2], axis=1)
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-12)


def replay(observations: list[list[TrackObservation]], refer_filter: ReferFilter) -> list[list[ReferredTrack]]:
    """The referred tracks of every frame of one recorded (stream, query) under another reporting rule."""
    return [refer_filter(frame) for frame in observations]


def _refer_filter_setting(name: str) -> property:
    """A read-only attribute of :class:`TrackLifecycle`: its ``refer_filter``'s setting ``name``."""
    return property(lambda self: getattr(self.refer_filter, name), doc=f"The reporting rule's ``{name}``.")


@dataclass
class LifecycleStep:
    """What the lifecycle decided for one frame.

    ``keep_query_idx`` indexes the frame's queries (track queries first, then detect queries): those rows
    of the decoder outputs become the next frame's track queries, in this order, one per live track.
    """

    keep_query_idx: np.ndarray  # [T_next] int64
    referred: list[ReferredTrack] = field(default_factory=list)
    observations: list[TrackObservation] = field(default_factory=list)  # every live track, in query order
    born: list[int] = field(default_factory=list)
    ended: list[int] = field(default_factory=list)


class TrackLifecycle:
    """MOTR's runtime track management for one (stream, query) pair.

    Args:
        det_threshold: class score for a detect query to start a track, and (strictly above) for a
            track to be reported unless ``report_threshold`` is given. Higher: fewer false tracks, later
            births. Paper: 0.7.
        refer_threshold: refer score (strictly above) for a reported track to count as referred.
            Paper: 0.5.
        keep_threshold: a live track below this class score counts a miss. Lower keeps tracks through
            occlusions longer, at the cost of ghost tracks. MOTR: 0.6.
        miss_tolerance_frames: consecutive misses after which a track ends. MOTR: 5.
        refer_momentum: ``m`` of the track's refer-score moving average, in ``[0, 1)``; 0 (the paper)
            decides on each frame's own refer score.
        max_tracks: most live tracks carried; the weakest births are refused beyond it (bounds the
            decoder's dynamic query count and so its memory).
        id_counter: source of new IDs; inject one to share a counter, default counts from 1.
        report_threshold: class score (strictly above) for a live track to be reported; None (MOTR's
            rule) means ``det_threshold``. Must lie in ``[keep_threshold, 1]``.
        report_overlap_iou: a reported track overlapping an older reported one by IoU above this is not
            reported in that frame (a duplicate); 1 (the paper) reports every one.
        referred_det_threshold: a second, lower birth threshold for detect queries whose refer score is
            ``>= referred_det_refer``; None (MOTR) means ``det_threshold`` for every detect query. Must lie
            in ``[0, det_threshold]``.
        referred_det_refer: the refer score a detect query needs for ``referred_det_threshold``.
    """

    def __init__(
        self,
        det_threshold: float = 0.7,
        refer_threshold: float = 0.5,
        keep_threshold: float = 0.6,
        miss_tolerance_frames: int = 5,
        max_tracks: int = 100,
        id_counter: Iterator[int] | None = None,
        refer_momentum: float = 0.0,
        report_threshold: float | None = None,
        report_overlap_iou: float = 1.0,
        referred_det_threshold: float | None = None,
        referred_det_refer: float = 0.5,
    ) -> None:
        TrackerConfig(
            det_threshold=det_threshold, refer_threshold=refer_threshold, keep_threshold=keep_threshold,
            miss_tolerance_frames=miss_tolerance_frames, max_tracks=max_tracks, refer_momentum=refer_momentum,
            report_threshold=report_threshold, report_overlap_iou=report_overlap_iou,
            referred_det_threshold=referred_det_threshold, referred_det_refer=referred_det_refer,
        ).validate("TrackLifecycle")
        if keep_threshold > det_threshold:  # a track is born at a score that keeps it alive
            raise ValueError(f"TrackLifecycle.keep_threshold: must be <= det_threshold ({det_threshold}), "
                             f"got {keep_threshold!r}")
        report_threshold = det_threshold if report_threshold is None else report_threshold
        self.det_threshold = det_threshold
        self.referred_det_threshold = referred_det_threshold
        self.referred_det_refer = referred_det_refer
        self.keep_threshold = keep_threshold
        self.miss_tolerance_frames = miss_tolerance_frames
        self.max_tracks = max_tracks
        self.refer_filter = ReferFilter(report_threshold, refer_threshold, refer_momentum, report_overlap_iou)
        self._id_counter = id_counter if id_counter is not None else itertools.count(1)
        self.tracks: list[Track] = []  # one per carried track query, in query order
        self.last_step: LifecycleStep | None = None  # what step() decided last (its observations: replay)

    @classmethod
    def from_config(cls, tracker_cfg, id_counter: Iterator[int] | None = None) -> TrackLifecycle:
        """From an ``echotrack.config.TrackerConfig`` (or anything with its fields)."""
        return cls(
            det_threshold=tracker_cfg.det_threshold,
            refer_threshold=tracker_cfg.refer_threshold,
            keep_threshold=tracker_cfg.keep_threshold,
            miss_tolerance_frames=tracker_cfg.miss_tolerance_frames,
            max_tracks=tracker_cfg.max_tracks,
            id_counter=id_counter,
            refer_momentum=getattr(tracker_cfg, "refer_momentum", 0.0),
            report_threshold=getattr(tracker_cfg, "report_threshold", None),
            report_overlap_iou=getattr(tracker_cfg, "report_overlap_iou", 1.0),
            referred_det_threshold=getattr(tracker_cfg, "referred_det_threshold", None),
            referred_det_refer=getattr(tracker_cfg, "referred_det_refer", 0.5),
        )

    def births(self, scores: np.ndarray, refer_scores: np.ndarray) -> np.ndarray:
        """Which detect queries (class and refer probabilities, ``[D]`` each) may start a track: class score
        ``>= det_threshold``, or ``>= referred_det_threshold`` with a refer score ``>= referred_det_refer``
        (before the ``max_tracks`` cap)."""
        born = np.asarray(scores) >= self.det_threshold
        if self.referred_det_threshold is not None:
            born |= (np.asarray(scores) >= self.referred_det_threshold) & (
                np.asarray(refer_scores) >= self.referred_det_refer)
        return born

    @property
    def num_track_queries(self) -> int:
        return len(self.tracks)

    def reset(self) -> None:
        self.tracks = []
        self.last_step = None
        self.refer_filter = ReferFilter(self.report_threshold, self.refer_threshold, self.refer_momentum,
                                        self.report_overlap_iou)

    # the reporting rule's settings, read from its ReferFilter
    refer_threshold = _refer_filter_setting("refer_threshold")
    report_threshold = _refer_filter_setting("report_threshold")
    refer_momentum = _refer_filter_setting("refer_momentum")
    report_overlap_iou = _refer_filter_setting("report_overlap_iou")

    def step_logits(self, class_logits: np.ndarray, refer_logits: np.ndarray,
                    boxes_cxcywh: np.ndarray) -> LifecycleStep:
        """``step`` from the last decoder layer's raw outputs (``[Q, C]``, ``[Q]``, ``[Q, 4]``): the
        post-processing every backend shares (class score = max sigmoid over classes)."""
        return self.step(sigmoid(class_logits).max(axis=-1), sigmoid(refer_logits), boxes_cxcywh)

    def step(self, scores: np.ndarray, refer_scores: np.ndarray, boxes_cxcywh: np.ndarray) -> LifecycleStep:
        """Advance one frame.

        Args:
            scores: ``[Q]`` class probability of every query (max over classes), track queries first.
            refer_scores: ``[Q]`` refer probability.
            boxes_cxcywh: ``[Q, 4]`` normalised boxes.
        """
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        refer_scores = np.asarray(refer_scores, dtype=np.float64).reshape(-1)
        boxes_cxcywh = np.asarray(boxes_cxcywh, dtype=np.float32).reshape(-1, 4)
        num_queries = scores.shape[0]
        num_tracks = len(self.tracks)
        if refer_scores.shape[0] != num_queries or boxes_cxcywh.shape[0] != num_queries:
            raise ValueError(
                f"scores ({num_queries}), refer_scores ({refer_scores.shape[0]}) and boxes "
                f"({boxes_cxcywh.shape[0]}) must have one row per query"
            )
        if num_queries < num_tracks:
            raise ValueError(f"got {num_queries} queries but {num_tracks} live tracks to update")

        keep: list[int] = []
        kept_tracks: list[Track] = []
        step = LifecycleStep(keep_query_idx=np.zeros(0, dtype=np.int64))
        for i, track in enumerate(self.tracks):
            track.age_frames += 1
            if scores[i] >= self.keep_threshold:
                track.misses = 0
                track.state = TrackState.ACTIVE
            else:
                track.misses += 1
                track.state = TrackState.LOST
            if track.misses >= self.miss_tolerance_frames:
                track.state = TrackState.ENDED
                step.ended.append(track.track_id)
                continue
            keep.append(i)
            kept_tracks.append(track)

        detect_idx = np.arange(num_tracks, num_queries)
        candidates = detect_idx[self.births(scores[num_tracks:], refer_scores[num_tracks:])]
        candidates = candidates[np.argsort(-scores[candidates], kind="stable")]
        room = max(self.max_tracks - len(kept_tracks), 0)
        for i in candidates[:room]:
            track = Track(track_id=next(self._id_counter), state=TrackState.ACTIVE)
            keep.append(int(i))
            kept_tracks.append(track)
            step.born.append(track.track_id)

        step.observations = [
            TrackObservation(track.track_id, boxes_cxcywh[i].copy(), float(scores[i]), float(refer_scores[i]),
                             born=track.age_frames == 0)
            for i, track in zip(keep, kept_tracks)
        ]
        step.referred = self.refer_filter(step.observations)
        for track in kept_tracks:
            track.refer_score = self.refer_filter.smoothed(track.track_id)
        self.tracks = kept_tracks
        step.keep_query_idx = np.asarray(keep, dtype=np.int64)
        self.last_step = step
        return step


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Numerically stable logistic function (decoder logits to probabilities)."""
    x = np.asarray(x, dtype=np.float64)
    out = np.empty_like(x)
    pos = x >= 0
    out[pos] = 1.0 / (1.0 + np.exp(-x[pos]))
    ex = np.exp(x[~pos])
    out[~pos] = ex / (1.0 + ex)
    return out


def box_cxcywh_to_xyxy_px(boxes_cxcywh: np.ndarray, image_wh: tuple[int, int]) -> np.ndarray:
    """Normalised ``cxcywh`` boxes to pixel ``xyxy`` in a ``(width, height)`` frame."""
    w, h = image_wh
    b = np.asarray(boxes_cxcywh, dtype=np.float64).reshape(-1, 4)
    x0 = (b[:, 0] - 0.5 * b[:, 2]) * w
    y0 = (b[:, 1] - 0.5 * b[:, 3]) * h
    x1 = (b[:, 0] + 0.5 * b[:, 2]) * w
    y1 = (b[:, 1] + 0.5 * b[:, 3]) * h
    return np.stack([x0, y0, x1, y1], axis=1)
