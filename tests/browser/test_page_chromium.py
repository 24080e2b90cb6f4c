"""The browser page (``GET /``, service/static/app) in real headless Chromium against a live server with the
bundled model. Chromium's fake devices play the bundled demo clip: the microphone plays its spoken query,
the camera its frames (a y4m file); the second test chooses the clip as a video file instead.

What is checked: the page records the query from the microphone as a WAV libsndfile reads (16 kHz mono
16-bit) and the server answers ``query_added`` with about the clip's duration; the page streams frames, one
in flight (the server drops none); every box the page drew is a track the server sent, in its query's
colour (the WebSocket messages as Chromium received them, from its performance log); the referred cars
show up; the API key goes as header and subprotocol, never in a URL. The second test saves a screenshot of the
page; with ``ECHOTRACK_WRITE_SCREENSHOT=1`` it replaces docs/page.png, which the README shows.

Needs Chromium and chromedriver (Debian: ``apt-get install chromium chromium-driver``) and selenium (the
``dev`` extra); skipped without them."""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import time
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
import soundfile as sf

webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed (the dev extra)")
from selenium.webdriver.common.by import By  # noqa: E402

from echotrack.models import DEFAULT_DIR  # noqa: E402
from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402
from service.testing import serve_in_thread  # noqa: E402

CHROMIUM = next(filter(None, map(shutil.which, ("chromium", "chromium-browser", "google-chrome"))), None)
CHROMEDRIVER = shutil.which("chromedriver")
if CHROMIUM is None or CHROMEDRIVER is None:
    pytest.skip("needs Chromium and chromedriver on PATH (Debian: apt-get install chromium chromium-driver)",
                allow_module_level=True)

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]
DEMO = DEFAULT_DIR / "demo"
DOCS_SCREENSHOT = ROOT / "docs" / "page.png"
FPS = 10
API_KEY = "browser-test-key"
QUERY_S = sf.info(DEMO / "query.wav").duration
STATE = "return window.echotrack && window.echotrack.state"


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> dict[str, Path]:
    """The demo clip as Chromium's fake devices and a file input take it: query.wav, clip.y4m, clip.webm."""
    root = tmp_path_factory.mktemp("clip")
    frames = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in sorted((DEMO / "frames").glob("*.png"))]
    height, width = frames[0].shape[:2]
    with open(root / "clip.y4m", "wb") as out:  # YUV4MPEG2: a header line, then FRAME + the I420 planes
        out.write(f"YUV4MPEG2 W{width} H{height} F{FPS}:1 Ip A1:1 C420jpeg\n".encode())
        for rgb in frames:
            out.write(b"FRAME\n" + cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_I420).tobytes())
    with av.open(str(root / "clip.webm"), "w") as container:  # VP8 WebM: Chromium plays it
        stream = container.add_stream("libvpx", rate=FPS)
        stream.width, stream.height, stream.pix_fmt, stream.bit_rate = width, height, "yuv420p", 2_000_000
        for rgb in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")))
        container.mux(stream.encode())
    shutil.copy(DEMO / "query.wav", root / "query.wav")
    return {"wav": root / "query.wav", "y4m": root / "clip.y4m", "webm": root / "clip.webm"}


@pytest.fixture(scope="module")
def engine():
    from echotrack.engine import Engine

    return Engine(DEFAULT_DIR, threads=2)


@pytest.fixture
def browser(clip):
    """``browser(camera=True)``: headless Chromium whose fake microphone plays the query (and fake camera
    the clip), logging the network for the WebSocket messages it receives."""
    drivers = []

    def make(camera: bool):
        options = webdriver.ChromeOptions()
        options.binary_location = CHROMIUM
        for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                    "--window-size=1000,1000", "--autoplay-policy=no-user-gesture-required",
                    "--use-fake-ui-for-media-stream", "--use-fake-device-for-media-stream",
                    f"--use-file-for-fake-audio-capture={clip['wav']}%noloop"):  # then silence
            options.add_argument(arg)
        if camera:
            options.add_argument(f"--use-file-for-fake-video-capture={clip['y4m']}")
        options.set_capability("goog:loggingPrefs", {"performance": "ALL"})
        driver = webdriver.Chrome(options=options, service=webdriver.ChromeService(executable_path=CHROMEDRIVER))
        drivers.append(driver)
        driver.set_page_load_timeout(30)
        driver.set_script_timeout(30)
        return driver

    yield make
    for driver in drivers:
        driver.quit()


def check_recorded_duration(duration_s: float) -> None:
    """The recording stops once the query was played, a little later (the test's polling, the click)."""
    assert QUERY_S <= duration_s <= QUERY_S + 1.5


def wait_for(driver, script: str, what: str, timeout_s: float):
    """Poll ``script`` (JavaScript returning a value) until it is truthy; fail with the page's state."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = driver.execute_script(script)
        if value:
            return value
        if time.monotonic() > deadline:
            state = driver.execute_script(STATE) or {}
            summary = {k: state.get(k) for k in ("sent", "processed", "dropped", "errors", "pageErrors", "closed")}
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; page state {summary}")
        time.sleep(0.1)


def record_query(driver) -> None:
    """Press Record, let the fake microphone play the whole query, press Stop recording."""
    count = driver.execute_script("return window.echotrack.state.queries.length")
    driver.find_element(By.ID, "record").click()
    wait_for(driver, f"return window.echotrack.state.recordingS >= {QUERY_S}", "the recording", 20)
    driver.find_element(By.ID, "record").click()
    wait_for(driver, f"return window.echotrack.state.queries.length > {count}", "the recorded query", 10)


def received_messages(driver) -> tuple[list[dict], list[dict]]:
    """(the JSON messages Chromium received on WebSockets, its network events), from the performance log."""
    events = [json.loads(entry["message"])["message"] for entry in driver.get_log("performance")]
    messages = [json.loads(e["params"]["response"]["payloadData"]) for e in events
                if e["method"] == "Network.webSocketFrameReceived" and e["params"]["response"]["opcode"] == 1]
    return messages, events


def check_recorded_wav(state: dict) -> None:
    """The page's WAV: 16 kHz mono 16-bit PCM that libsndfile reads, and the demo query's sound."""
    data = base64.b64decode(state["queries"][0]["payload"]["audio_b64"])
    info = sf.info(io.BytesIO(data))
    assert (info.samplerate, info.channels, info.subtype) == (16000, 1, "PCM_16")
    recorded, _ = sf.read(io.BytesIO(data), dtype="float32")
    reference, _ = sf.read(DEMO / "query.wav", dtype="float32")
    n = min(len(recorded), len(reference))
    envelope = [np.convolve(np.abs(x[:n]), np.ones(400) / 400, "valid") for x in (recorded, reference)]
    assert np.corrcoef(*envelope)[0, 1] > 0.5  # the same words, whatever the resampling did to the samples


def check_drawn_equals_sent(state: dict, messages: list[dict]) -> dict[int, dict]:
    """Every frame the server answered was drawn, with exactly its tracks, each in its query's colour; one
    frame in flight, so the server dropped none. Returns the tracks messages by frame."""
    tracks = {m["frame"]: m for m in messages if m["type"] == "tracks"}
    assert tracks and [d["frame"] for d in state["drawnFrames"]] == sorted(tracks)
    colours = {q["queryId"]: q["colour"] for q in state["queries"]}
    assert len(set(colours.values())) == len(colours)  # one colour per query
    for drawn in state["drawnFrames"]:
        sent = sorted((qid, t["track_id"], t["box_xyxy"], t["refer_score"])
                      for qid, ts in tracks[drawn["frame"]]["results"].items() for t in ts)
        assert sorted((b["query_id"], b["track_id"], b["box_xyxy"], b["refer_score"]) for b in drawn["boxes"]) == sent
        assert all(b["colour"] == colours[b["query_id"]] for b in drawn["boxes"])
        assert set(tracks[drawn["frame"]]["results"]) == set(colours)  # every query answered in every frame
    assert all(m["dropped"] == [] for m in tracks.values())
    assert [m for m in messages if m["type"] == "error"] == []
    return tracks


OVERLAY_PIXELS = """
const s = window.echotrack.state, ctx = document.getElementById("overlay").getContext("2d");
const [kx, ky] = s.drawn ? s.drawn.scale : [1, 1], w = ctx.canvas.width;
return s.drawn && s.drawn.boxes.map((b) => [b.colour, Array.from(ctx.getImageData(
  Math.min(b.box_xyxy[0] * kx, w - 1), (b.box_xyxy[1] + b.box_xyxy[3]) / 2 * ky, 1, 1).data)]);
"""


def drawn_in_colour(pixels: list) -> bool:
    """Most boxes' left edges show their query's colour on the overlay (another box may cross one)."""
    same = [rgba[3] > 200 and all(abs(int(colour[i:i + 2], 16) - v) <= 8 for i, v in zip((1, 3, 5), rgba))
            for colour, rgba in pixels]
    return len(same) > 0 and sum(same) >= len(same) / 2


def stream_until_tracked(driver, min_frames: int, timeout_s: float) -> list:
    """Wait for ``min_frames`` answered frames, a third of them with tracks, the latest drawn with boxes;
    returns the overlay's pixel colour on each box's left edge, next to the colour it should have."""
    wait_for(driver, f"""const s = window.echotrack.state;
        return s.processed >= {min_frames} && s.drawn && s.drawn.boxes.length > 0
          && s.drawnFrames.filter((d) => d.boxes.length).length >= {min_frames} / 3""",
             "frames with the referred cars", timeout_s)
    return driver.execute_script(OVERLAY_PIXELS)


def test_camera_and_microphone_with_an_api_key(browser, engine):
    driver = browser(camera=True)
    with serve_in_thread(create_app(Settings(api_key=API_KEY), engine=engine)) as url:
        driver.get(url + "/")
        wait_for(driver, "return !document.getElementById('key-form').hidden", "the API key form", 20)
        driver.find_element(By.ID, "api-key").send_keys(API_KEY + "\n")
        wait_for(driver, "return window.echotrack.state.model", "GET /v1/model with the key", 20)
        record_query(driver)
        driver.find_element(By.ID, "start").click()
        added = wait_for(driver, "return window.echotrack.state.queryAdded[0]", "query_added", 30)
        check_recorded_duration(added["duration_s"])
        pixels = stream_until_tracked(driver, min_frames=8, timeout_s=120)
        driver.find_element(By.ID, "stop").click()
        end = wait_for(driver, "return window.echotrack.state.end", "the end of the stream", 30)
        state = driver.execute_script(STATE)
        messages, events = received_messages(driver)
    check_recorded_wav(state)
    tracks = check_drawn_equals_sent(state, messages)
    assert end["dropped"] == 0 and end["processed"] == len(tracks) == state["sent"]
    assert [m["query_id"] for m in messages if m["type"] == "query_added"] == [added["query_id"]]
    assert drawn_in_colour(pixels)
    handshakes = [e["params"]["request"]["headers"] for e in events
                  if e["method"] == "Network.webSocketWillSendHandshakeRequest"]
    assert len(handshakes) == 1
    offered = {k.lower(): v for k, v in handshakes[0].items()}["sec-websocket-protocol"]
    assert [p.strip() for p in offered.split(",")] == ["echotrack", f"key.{API_KEY}"]
    urls = [e["params"].get("url") or e["params"].get("request", {}).get("url", "") for e in events
            if e["method"] in ("Network.webSocketCreated", "Network.requestWillBeSent")]
    assert urls and not [u for u in urls if API_KEY in u]


def test_video_file_with_a_recorded_and_an_uploaded_query(browser, engine, clip, tmp_path):
    driver = browser(camera=False)
    with serve_in_thread(create_app(Settings(), engine=engine)) as url:
        driver.get(url + "/app")
        wait_for(driver, "return window.echotrack.state.model", "GET /v1/model", 20)
        assert not driver.find_element(By.ID, "key-form").is_displayed()
        driver.find_element(By.ID, "source-file").click()
        driver.find_element(By.ID, "video-file").send_keys(str(clip["webm"]))
        record_query(driver)
        driver.find_element(By.ID, "audio-file").send_keys(str(clip["wav"]))
        wait_for(driver, "return window.echotrack.state.queries.length === 2", "the uploaded query", 10)
        driver.find_element(By.CSS_SELECTOR, "#speed option[value='0.5']").click()
        driver.find_element(By.ID, "start").click()
        added = wait_for(driver, "const a = window.echotrack.state.queryAdded; return a.length === 2 && a",
                         "two query_added", 30)
        check_recorded_duration(added[0]["duration_s"])
        assert added[1]["duration_s"] == pytest.approx(QUERY_S, abs=1e-3)  # the file as it is
        pixels = stream_until_tracked(driver, min_frames=6, timeout_s=120)
        save_screenshot(driver, tmp_path / "page.png")
        end = wait_for(driver, "return window.echotrack.state.end", "the end of the video", 120)
        state = driver.execute_script(STATE)
        messages, _ = received_messages(driver)
    tracks = check_drawn_equals_sent(state, messages)
    assert end["dropped"] == 0 and end["processed"] == len(tracks) == state["sent"]
    assert drawn_in_colour(pixels)
    drawn_colours = {b["colour"] for d in state["drawnFrames"] for b in d["boxes"]}
    assert len(drawn_colours) == 2  # both queries find the cars, each in its colour


def save_screenshot(driver, path) -> None:
    """The page with boxes drawn, cut to its content, as a 256-colour PNG (small enough to commit), at
    ``path`` and, with ``ECHOTRACK_WRITE_SCREENSHOT=1``, at docs/page.png."""
    if os.environ.get("ECHOTRACK_WRITE_SCREENSHOT") == "1":
        path = DOCS_SCREENSHOT
    png = driver.get_screenshot_as_png()
    try:
        from PIL import Image  # optional here: without Pillow the screenshot is kept as Chromium wrote it
    except ImportError:
        path.write_bytes(png)
        return
    image = Image.open(io.BytesIO(png)).convert("RGB")
    height = driver.execute_script("return document.body.scrollHeight")
    image.crop((0, 0, image.width, min(image.height, int(height)))).quantize(256).save(path, optimize=True)
    assert path.stat().st_size > 10_000
