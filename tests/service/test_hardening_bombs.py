"""Decompression bombs (issue 44, item 2): small inputs that decode to gigabytes are refused from their
headers, or as soon as decoding passes a limit, and the worker's peak resident memory grows by less than
the documented budget (service.settings.MEMORY_BUDGET_MB). Each attack runs in a subprocess on a fresh
app (the fake engine, default settings); the subprocess first serves one small valid request of the same
kind (imports, decoders), resets its peak (/proc/self/clear_refs) and reports VmRSS before and VmHWM after."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import pytest
import soundfile as sf

from service.settings import MEMORY_BUDGET_MB, Settings
from service.testing import deflate_tiff, frame_bytes, h264_video, jpeg_with_junk, silent_flac, wav_bytes, webp_header

ROOT = Path(__file__).resolve().parents[2]
CHILD = r"""
import json, sys
from fastapi.testclient import TestClient
from service.app import create_app
from service.settings import Settings
from service.testing import FakeEngine, frame_bytes, wav_bytes

def memory(field):
    for line in open("/proc/self/status"):
        if line.startswith(field):
            return int(line.split()[1]) * 1024

kind, bomb, warm = sys.argv[1], open(sys.argv[2], "rb").read(), open(sys.argv[3], "rb").read()
client = TestClient(create_app(Settings(), engine=FakeEngine()))
client.__enter__()
query = ("q.wav", wav_bytes(1.0), "audio/wav")

def attack(data):
    if kind == "audio":
        r = client.post("/v1/queries", files={"audio": ("q.flac", data, "audio/flac")})
        return r.status_code, r.json().get("error", {}).get("code")
    if kind == "frame":
        with client.websocket_connect("/v1/stream") as ws:
            ws.receive_json()
            ws.send_bytes(data)
            reply = ws.receive_json()
            return reply["type"], reply.get("code")
    r = client.post("/v1/track", files={"video": ("v.mp4", data, "video/mp4"), "audio": query})
    return r.status_code, r.json().get("error", {}).get("code") if r.status_code != 200 else "ok"

warm_result = attack(warm)
try:
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # the peak (VmHWM) starts again from the current RSS
    reset = True
except OSError:
    reset = False
before = memory("VmRSS:") if reset else memory("VmHWM:")
result = attack(bomb)
print(json.dumps({"warm": warm_result, "result": result, "growth": memory("VmHWM:") - before, "reset": reset}))
"""


def _attack(kind: str, bomb: bytes, warm: bytes, tmp_path: Path) -> dict:
    (tmp_path / "bomb").write_bytes(bomb)
    (tmp_path / "warm").write_bytes(warm)
    out = subprocess.run([sys.executable, "-c", CHILD, kind, str(tmp_path / "bomb"), str(tmp_path / "warm")],
                         cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["growth"] < MEMORY_BUDGET_MB * 1024 * 1024, report
    return report


# ---- the tests ------------------------------------------------------------------------------------------
def test_a_flac_of_an_hour_of_silence(tmp_path):
    bomb = silent_flac(3600)
    assert len(bomb) < 1_000_000
    report = _attack("audio", bomb, wav_bytes(1.0), tmp_path)
    assert report["warm"][0] == 201 and report["result"] == [422, "audio_duration"]


def test_a_flac_whose_header_hides_its_length_is_cut_off_while_decoding(tmp_path):
    """The same hour with the total sample count zeroed in the STREAMINFO header (FLAC allows "unknown"):
    decoding in blocks stops just past the limit."""
    bomb = bytearray(silent_flac(3600))
    info = 8  # "fLaC", then the STREAMINFO block header (4 bytes); total samples: its bytes 13.5-17
    bomb[info + 13] &= 0xF0
    bomb[info + 14 : info + 18] = b"\x00\x00\x00\x00"
    assert sf.info(io.BytesIO(bytes(bomb))).frames > 2**62  # libsndfile: "unknown"
    report = _attack("audio", bytes(bomb), wav_bytes(1.0), tmp_path)
    assert report["result"] == [422, "audio_duration"]


@pytest.mark.parametrize("name, make, code", [
    ("jpeg 8000x8000 with a junk byte", lambda: jpeg_with_junk(8000, 8000), "frame_too_many_pixels"),
    ("tiff 12000x12000", lambda: deflate_tiff(12000, 12000), "frame_decode"),  # not JPEG, PNG or WebP
    ("webp 16383x16383", lambda: webp_header(16383, 16383), "frame_too_many_pixels"),
])
def test_frame_bombs_are_refused_from_their_headers(tmp_path, name, make, code):
    bomb = make()
    assert len(bomb) <= Settings().max_frame_bytes, name
    report = _attack("frame", bomb, frame_bytes(), tmp_path)
    assert report["warm"][0] == "tracks" and report["result"] == ["error", code], name


def test_a_small_video_of_huge_frames(tmp_path):
    bomb = h264_video(tmp_path / "huge.mp4", 8192, 8192, 2)
    warm = h264_video(tmp_path / "small.mp4", 96, 64, 2)
    assert len(bomb) < 1_000_000
    report = _attack("video", bomb, warm, tmp_path)
    assert report["warm"] == [200, "ok"] and report["result"] == [413, "video_too_many_pixels"]
