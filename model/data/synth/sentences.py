"""Echo-Synth's expressions: the object-language relationship library and the sentences built from it.

A query names a class (or "vehicles") and optionally a colour, a position and a movement; it refers, in each
frame, to the objects in view that have those attributes in that frame (:func:`referred_label`). The same
phrase tables build the sentences (short: Echo-KITTI's style, long: Echo-KITTI+'s) and read them back
(:func:`sentence_attributes`, :func:`sentence_motion`), so diagnostics can break results down by what a
sentence asks for.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from model.data.synth.scenes import COLOURS, VEHICLES, SceneObject, position_of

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


def _words(sentence: str) -> str:
    """The sentence's lower-case words, space-separated and padded with a space on either side."""
    return " " + " ".join(re.findall(r"[a-z]+", sentence.lower())) + " "


def sentence_attributes(sentence: str) -> frozenset[str]:
    """Which attributes besides the class an Echo-Synth sentence names: ``colour``, ``position``, ``motion``.

    Read from the same phrase tables that build the sentences, so that diagnostics can break results down
    by what a sentence asks for (``research/diagnose.py``).
    """
    text = _words(sentence)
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
    text = _words(sentence)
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
class Query:
    """One attribute combination of the relationship library (``None``: the attribute is not named)."""

    noun: str  # a class or "vehicle"
    colour: str | None
    position: str | None
    motion: str | None

    def matches(self, cls: str, colour: str, position: str, motion: str) -> bool:
        """Whether an object with these attributes in a frame is referred to in that frame."""
        return not failed_attributes(self.noun, self.colour, self.position, self.motion, cls, colour, position,
                                     motion)

    def sentence(self, length: str) -> str:
        """The query as a ``"short"`` or a ``"long"`` sentence."""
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


def _frame_attributes(obj: SceneObject, t: int) -> tuple[str, str, str, str]:
    return obj.cls, obj.colour, position_of(obj.x_m[t]), obj.motion[t]


def _candidate_queries(visible: list[list[tuple[SceneObject, np.ndarray]]]) -> list[Query]:
    """Every query that some object in view has on some frame (each attribute named or not)."""
    found: set[Query] = set()
    for t, frame in enumerate(visible):
        for obj, _ in frame:
            cls, colour, position, motion = _frame_attributes(obj, t)
            for noun in (cls, "vehicle") if cls in VEHICLES else (cls,):
                for c in (colour, None):
                    for p in (position, None):
                        for m in (motion, None):
                            found.add(Query(noun, c, p, m))
    return sorted(found, key=lambda q: (q.noun, q.colour or "", q.position or "", q.motion or ""))


def referred_label(query: Query, visible, num_frames: int) -> dict[str, list[int]]:
    """The expression file's ``label``: per frame (a string key), the ids of the objects in view it refers to."""
    return {
        str(t): sorted(o.obj_id for o, _ in visible[t] if query.matches(*_frame_attributes(o, t)))
        for t in range(num_frames)
    }


def _query_weight(query: Query, label: dict[str, list[int]], visible, num_frames: int) -> float:
    """How much :func:`choose_expressions` favours ``query``: its distractors (objects of its noun it does not
    refer to), a referred set that changes over time, several referred objects; fewer for no or all filters."""
    referred_ever = {i for ids in label.values() for i in ids}
    noun_query = Query(query.noun, None, None, None)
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
    return weight


def choose_expressions(rng, visible, num_frames: int) -> list[tuple[Query, dict[str, list[int]]]]:
    """Pick 6-10 queries, favouring ones with distractors (same noun, not referred) and time-varying ones."""
    candidates, weights = [], []
    for query in _candidate_queries(visible):
        label = referred_label(query, visible, num_frames)
        if sum(bool(ids) for ids in label.values()) < min(2, num_frames):
            continue
        candidates.append((query, label))
        weights.append(_query_weight(query, label, visible, num_frames))
    count = min(len(candidates), int(rng.integers(6, 11)))
    if count == 0:
        return []
    p = np.array(weights) / np.sum(weights)
    picked = rng.choice(len(candidates), size=count, replace=False, p=p)
    return [candidates[i] for i in sorted(picked)]


def slug(text: str, max_chars: int = 60) -> str:
    """``text`` as a file-name stem: lower-case words joined by ``-``, at most ``max_chars`` characters."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:max_chars].rstrip("-")
