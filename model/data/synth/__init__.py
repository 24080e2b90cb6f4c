"""Echo-Synth: a procedural synthetic AR-MOT benchmark written in the Echo-KITTI layout.

It follows the paper's benchmark recipe (Sec. "Established Benchmarks", Annotation Rules): every object
has a class, a colour, a position and a movement; an *object-language relationship library* maps each
attribute combination to the frame IDs where an object has it, and each expression is the sentence for
one combination, spoken (``model.data.tts``: espeak-ng, optionally flite too) by a male or female voice at some
speed and noise level. Short and long sentences stand in for Echo-KITTI and Echo-KITTI+.

Scenes are dash-cam views of a three-lane road in perspective (``scenes``: the camera, the objects and
their trajectories; ``draw``: the frames). Position and movement are labelled **per frame** ("turning-left"
only while the lateral drift lasts, "left"/"ahead"/"right" from the lane the object is in), so a sentence's
referred set changes over time (``sentences``: the queries, their sentences and referred sets).

Layout written under ``out_dir`` (``write``; ARCHITECTURE.md, "Dataset layout")::

    KITTI/training/image_02/<video>/<frame:06d>.png
    KITTI/labels_with_ids/image_02/<video>/<frame:06d>.txt   class_id obj_id x y w h  (normalised, top-left)
    expression/<video>/<name>.json   {"label": {"<frame>": [ids]}, "ignore": [], "video_name", "sentence",
                                      "voice", "gender", "speed", "snr_db", "condition", "length",
                                      "attributes", "tts": {"engine", "voice"[, "f0_mean_hz"]}}; every
                                      frame 0..F-1 has a key (empty list allowed)
    audio-expression/<video>/<name>.wav   16 kHz mono PCM-16
    KITTI/attributes/image_02/<video>.json   {"colour": {"<obj_id>": colour}, "motion": {"<obj_id>": [motion
                                      of every frame 0..F-1]}, "position": (the same)}: each object's
                                      attributes, for diagnostics (research/diagnose.py); not in Echo-KITTI
    seqmap-train.txt, seqmap-test.txt     "name" then "<video>+<name>" rows
    split.json                            train/test videos, size, classes, colours, generator arguments
                                          (voices per engine, speeds, SNRs, seed; ``fresh_from`` for a draw of
                                          ``fresh``: voices, speeds, SNRs and a seed no given dataset used)

With ``renditions=K > 1`` each expression is spoken K times, by independently drawn voices, speeds and
noise, and written as K expressions of its video (``<name>``, ``<name>-r1``, ...; same labels and
sentence): more voices per sentence for training, in the layout every loader reads. The first rendition
is the one ``renditions=1`` writes, so the scenes, sentences and first audio do not depend on K.
"""

from model.data.layouts import ATTRIBUTE_MOTIONS as MOTIONS
from model.data.layouts import ATTRIBUTE_POSITIONS as POSITIONS
from model.data.layouts import ATTRIBUTES_TEMPLATE
from model.data.synth.draw import render_frames
from model.data.synth.fresh import fresh_draw, used_speech
from model.data.synth.scenes import CLASSES, COLOURS, CONDITIONS, VEHICLES, position_of
from model.data.synth.sentences import failed_attributes, sentence_attributes, sentence_motion
from model.data.synth.write import generate, run_from_args, write_attribute_files

__all__ = [
    "ATTRIBUTES_TEMPLATE",
    "CLASSES",
    "COLOURS",
    "CONDITIONS",
    "MOTIONS",
    "POSITIONS",
    "VEHICLES",
    "failed_attributes",
    "fresh_draw",
    "generate",
    "position_of",
    "render_frames",
    "run_from_args",
    "sentence_attributes",
    "sentence_motion",
    "used_speech",
    "write_attribute_files",
]
