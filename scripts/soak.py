"""Soak test of the EchoTrack service under attack: well-behaved streams keep being served, unhurt, while
hostile clients do their worst for a bounded time, against a server this script starts on loopback.

    python scripts/soak.py                       # 60 s, the fake engine, JSON report on stdout
    python scripts/soak.py --seconds 300 --out soak.json
    python scripts/soak.py --model DIR           # the real model (`echotrack serve --model DIR`)

Well-behaved: ``--streams`` (8) streams send frames at ``--fps`` each, one at a time (the next once the last
is answered), with a query, and end cleanly. Hostile, all at once, in turns until the time is up:

* non-reading clients: a raw WebSocket that sends bad messages and never reads the error replies, so the
  server's sends block; the server must drop it at its send deadline (``--send-timeout``);
* bombs: a FLAC of an hour of silence, JPEG / TIFF / WebP frames of gigapixels, a small video of huge
  frames; each must be refused (4xx or a stream error), never a 5xx;
* oversize and nested messages: text messages over the size limit, nested thousands deep, stuffed with
  values, and one past the server's frame limit (the connection must close with 1009).

The report (JSON): the well-behaved streams' frames sent, answered, dropped and lost (sent but never
answered: must be 0), the hostile clients' outcomes, the longest time a non-reading client held its slot
after the server's sends to it blocked (must be within the deadline, plus the second its close frame is
given and a grace for noticing: ``grace_s``), the 5xx count (the client's view and
the server's metrics: must be 0), the server's peak resident memory growth over its baseline (must be
under ``service.settings.MEMORY_BUDGET_MB``). Exit status 0 when every criterion holds.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients.client import EchoTrackClient, StreamLost  # noqa: E402
from service import testing  # noqa: E402
from service.app import ws_max_size  # noqa: E402
from service.settings import MEMORY_BUDGET_MB, Settings  # noqa: E402
from service.stream_session import CLOSE_GRACE_S  # noqa: E402
from service.testing import RED, RawWebSocket, frame_bytes, free_port, wav_bytes  # noqa: E402

# Beyond the deadline, a stalled stream's close frame gets CLOSE_GRACE_S before the connection is dropped, and
# this script needs GRACE_S to notice either (polling, a loaded machine).
GRACE_S = 1.0


def proc_status(pid: int, field: str) -> float:
    """``VmRSS`` / ``VmHWM`` of a process, in MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def start_server(args: argparse.Namespace, port: int) -> subprocess.Popen:
    """The service on 127.0.0.1:``port`` in a subprocess (the fake engine, or ``echotrack serve --model``),
    once it is ready."""
    env = dict(os.environ, ECHOTRACK_MAX_STREAMS=str(args.streams + 4), ECHOTRACK_SEND_TIMEOUT_S=str(args.send_timeout))
    env.pop("ECHOTRACK_API_KEY", None)
    if args.model:
        cmd = [sys.executable, "-m", "echotrack.cli", "serve", "--model", args.model, "--port", str(port)]
    else:  # what `echotrack serve` does, on the fake engine
        code = (f"import sys, uvicorn; sys.path.insert(0, {str(ROOT)!r}); from service.testing import fake_app; "
                "from service.limits import bound_allocator; bound_allocator(); "
                f"uvicorn.run(fake_app(), host='127.0.0.1', port={port}, log_level='warning', "
                f"ws_max_size={ws_max_size(Settings())})")
        cmd = [sys.executable, "-c", code]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env)
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return proc
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError(f"the server did not become ready (exit code {proc.poll()})")


def media(model: str | None) -> tuple[bytes, list[bytes]]:
    """A spoken query and frames: the bundled demo clip's for a real model, a 1 s tone and a red box for the
    fake engine (which refers a 1 s query to red)."""
    if model is None:
        return wav_bytes(1.0), [frame_bytes({RED: (10 + i, 10, 30 + i, 30)}) for i in range(10)]
    from echotrack.models import resolve_model_dir

    demo = resolve_model_dir(None) / "demo"
    return (demo / "query.wav").read_bytes(), [p.read_bytes() for p in sorted((demo / "frames").iterdir())]


# ---- the well-behaved ---------------------------------------------------------------------------------------
def good_stream(url: str, query_id: str, frames: list[bytes], fps: float, deadline: float) -> dict:
    """Frames one at a time at ``fps`` until ``deadline``, then ``end``; what was sent, answered, dropped."""
    out = {"sent": 0, "answered": 0, "dropped": 0, "errors": 0, "lost_connection": 0}
    with EchoTrackClient(url) as client, client.stream([query_id]) as stream:
        try:
            while time.monotonic() < deadline:
                start = time.monotonic()
                stream.send_frame(frames[out["sent"] % len(frames)])
                out["sent"] += 1
                message = stream.receive(timeout_s=60)
                out["answered"] += message["type"] == "tracks"
                out["errors"] += message["type"] == "error"
                out["dropped"] += len(message.get("dropped") or [])
                time.sleep(max(0.0, 1 / fps - (time.monotonic() - start)) if fps > 0 else 0)
            end = list(stream.end())[-1]
            out["end_matches"] = end["frames"] == out["sent"] and end["dropped"] == 0
        except StreamLost:
            out["lost_connection"] += 1
    return out


# ---- the hostile --------------------------------------------------------------------------------------------
def server_unsent(server_port: int, client_port: int) -> int | None:
    """Bytes the server's side of a loopback connection has queued and not yet sent (``tx_queue`` of
    /proc/net/tcp): while the client reads nothing it only grows, until the server's sends block."""
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            local, remote = int(fields[1].rsplit(":", 1)[1], 16), int(fields[2].rsplit(":", 1)[1], 16)
            if (local, remote) == (server_port, client_port):
                return int(fields[4].split(":")[0], 16)
    return None


def non_reader(url: str, deadline: float, send_timeout: float) -> dict:
    """Raw WebSockets that flood bad messages and never read the replies. For each: how long the server's
    sends to it were blocked (its unsent bytes no longer grew) before it dropped the connection."""
    out = {"connections": 0, "dropped_by_server": 0, "refused": 0, "stalls_s": []}
    server_port = int(url.rsplit(":", 1)[1])
    while time.monotonic() < deadline:
        hostile = RawWebSocket(url, rcvbuf=4096)
        if hostile.status != 101:
            out["refused"] += 1
            hostile.close()
            time.sleep(0.5)
            continue
        out["connections"] += 1
        client_port = hostile.sock.getsockname()[1]
        hostile.flood(json.dumps({"type": "dance"}), block_timeout_s=0.5)
        queued, progress = -1, time.monotonic()
        while time.monotonic() < progress + send_timeout + 60:
            if hostile.sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR):  # reset: the server dropped it
                out["dropped_by_server"] += 1
                out["stalls_s"].append(round(time.monotonic() - progress, 2))
                break
            now_queued = server_unsent(server_port, client_port)
            if now_queued != queued:  # the server sent (queued) more: its sends are not blocked yet
                queued, progress = now_queued, time.monotonic()
            time.sleep(0.05)
        hostile.close()
    return out


def make_bombs() -> dict:
    """The bombs (service.testing), made before the clock starts: the video takes seconds to encode."""
    with tempfile.TemporaryDirectory() as tmp:
        video = testing.h264_video(Path(tmp) / "huge.mp4", 8192, 8192, 2)
    return {"video": video, "audio": testing.silent_flac(3600),
            "frames": [testing.jpeg_with_junk(8000, 8000), testing.deflate_tiff(12000, 12000),
                       testing.webp_header(16383, 16383)]}


def bomber(url: str, deadline: float, bombs: dict) -> dict:
    """Decompression bombs over HTTP and the stream; the statuses and stream error codes they got."""
    audio, video, frames = bombs["audio"], bombs["video"], bombs["frames"]
    out = {"requests": 0, "statuses": {}, "stream_errors": {}}
    query = ("q.wav", wav_bytes(1.0), "audio/wav")
    with EchoTrackClient(url) as client:
        http = client._http
        while time.monotonic() < deadline:
            responses = [http.post("/v1/queries", files={"audio": ("q.flac", audio, "audio/flac")}),
                         http.post("/v1/track", files={"video": ("v.mp4", video, "video/mp4"), "audio": query})]
            for r in responses:
                out["statuses"][str(r.status_code)] = out["statuses"].get(str(r.status_code), 0) + 1
            with client.stream() as stream:
                for frame in frames:
                    stream.send_frame(frame)
                    code = stream.receive(timeout_s=60).get("code", "accepted")
                    out["stream_errors"][code] = out["stream_errors"].get(code, 0) + 1
            out["requests"] += len(responses) + len(frames)
            time.sleep(0.2)
    return out


def oversize(url: str, deadline: float) -> dict:
    """Text messages too long, too deep, too many values, and one past the server's frame limit."""
    limit = Settings().max_text_message_bytes
    messages = [json.dumps({"type": "query", "audio_b64": "A" * (limit + 1)}), "[" * 200_000,
                "[" + "0," * 100_000 + "0]", json.dumps({"type": "dance" * 10_000})]
    out = {"messages": 0, "errors": {}, "closed_1009": 0, "stream_went_on": 0}
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    ws_url = url.replace("http://", "ws://") + "/v1/stream"
    while time.monotonic() < deadline:
        with connect(ws_url, max_size=None, open_timeout=30) as ws:
            json.loads(ws.recv(timeout=30))  # ready
            for text in messages:
                ws.send(text)
                code = json.loads(ws.recv(timeout=60)).get("code")
                out["errors"][code] = out["errors"].get(code, 0) + 1
                out["messages"] += 1
            ws.send(frame_bytes())
            out["stream_went_on"] += json.loads(ws.recv(timeout=60))["type"] == "tracks"
            ws.send("A" * (limit + (1 << 20)))  # past ws_max_size too
            try:
                ws.recv(timeout=60)
            except ConnectionClosed as exc:
                out["closed_1009"] += exc.rcvd is not None and exc.rcvd.code == 1009
        time.sleep(0.5)
    return out


# ---- the run ------------------------------------------------------------------------------------------------
def run_all(url: str, args: argparse.Namespace, query_id: str, frames: list[bytes], bombs: dict) -> dict:
    """Every client in its own thread, all until the same deadline; their reports by role."""
    deadline = time.monotonic() + args.seconds
    results: dict[str, list] = {"good": [], "non_reader": [], "bomber": [], "oversize": []}
    jobs = [("good", good_stream, (url, query_id, frames, args.fps, deadline)) for _ in range(args.streams)]
    jobs += [("non_reader", non_reader, (url, deadline, args.send_timeout)), ("bomber", bomber, (url, deadline, bombs)),
             ("oversize", oversize, (url, deadline))]

    def work(role, function, arguments):
        try:
            results[role].append(function(*arguments))
        except Exception as exc:  # a client that failed is a finding, not a crash of the soak
            results[role].append({"failed": f"{type(exc).__name__}: {exc}"})

    threads = [threading.Thread(target=work, args=job, daemon=True) for job in jobs]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(args.seconds + 300)
    return results


def server_5xx(url: str) -> int:
    """5xx responses counted by the server's own metrics."""
    text = httpx.get(url + "/metrics", timeout=10).text
    return sum(int(float(m.group(1))) for m in re.finditer(r'^echotrack_http_requests_total\{[^}]*status="5\d\d"\} '
                                                          r"(\S+)$", text, re.M))


def summarise(results: dict, args: argparse.Namespace, url: str, rss: dict) -> dict:
    good = results["good"]
    sent = sum(g.get("sent", 0) for g in good)
    answered = sum(g.get("answered", 0) for g in good)
    stalls = [h for r in results["non_reader"] for h in r.get("stalls_s", [])]
    statuses = {k: v for r in results["bomber"] for k, v in r.get("statuses", {}).items()}
    client_5xx = sum(v for k, v in statuses.items() if k.startswith("5"))
    grace = CLOSE_GRACE_S + GRACE_S
    report = {
        "seconds": args.seconds, "engine": args.model or "fake", "send_timeout_s": args.send_timeout,
        "good_streams": {"streams": len(good), "frames_sent": sent, "frames_answered": answered,
                         "frames_dropped": sum(g.get("dropped", 0) for g in good),
                         "frames_lost": sent - answered, "errors": sum(g.get("errors", 0) for g in good),
                         "lost_connections": sum(g.get("lost_connection", 0) for g in good),
                         "ended_cleanly": all(g.get("end_matches") for g in good)},
        "non_reading": {**{k: sum(r.get(k, 0) for r in results["non_reader"])
                           for k in ("connections", "dropped_by_server", "refused")},
                        "max_stall_s": max(stalls, default=0.0), "grace_s": grace,
                        "held_past_deadline": sum(h > args.send_timeout + grace for h in stalls)},
        "bombs": {"statuses": statuses, "stream_errors": {k: v for r in results["bomber"]
                                                           for k, v in r.get("stream_errors", {}).items()}},
        "oversize": results["oversize"],
        "http_5xx": {"client": client_5xx, "server_metrics": server_5xx(url)},
        "rss_mb": rss,
        "failed_clients": [r["failed"] for rs in results.values() for r in rs if "failed" in r],
    }
    report["ok"] = bool(
        report["good_streams"]["frames_lost"] == 0 and report["good_streams"]["frames_dropped"] == 0
        and report["good_streams"]["ended_cleanly"] and report["good_streams"]["lost_connections"] == 0
        and report["non_reading"]["connections"] > 0
        and report["non_reading"]["dropped_by_server"] == report["non_reading"]["connections"]
        and report["non_reading"]["held_past_deadline"] == 0
        and client_5xx == 0 and report["http_5xx"]["server_metrics"] == 0
        and rss["growth"] < rss["budget"] and not report["failed_clients"]
        and "accepted" not in report["bombs"]["stream_errors"] and statuses and "200" not in statuses)
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0, help="how long the attack lasts (default: %(default)s)")
    p.add_argument("--model", default=None, help="an exported model directory (default: the fake engine)")
    p.add_argument("--streams", type=int, default=8, help="well-behaved streams (default: %(default)s)")
    p.add_argument("--fps", type=float, default=10.0, help="frames per second of each (default: %(default)s)")
    p.add_argument("--send-timeout", type=float, default=Settings().send_timeout_s,
                   help="the server's ECHOTRACK_SEND_TIMEOUT_S (default: %(default)s)")
    p.add_argument("--out", default=None, help="also write the report here")
    args = p.parse_args(argv)
    audio, frames = media(args.model)
    port = free_port()
    proc = start_server(args, port)
    url = f"http://127.0.0.1:{port}"
    try:
        with EchoTrackClient(url) as client:
            query_id = client.create_query(audio).query_id
            with client.stream([query_id]) as stream:  # warm-up: decoders, the first stream's allocations
                stream.send_frame(frames[0])
                stream.receive(timeout_s=60)
        Path(f"/proc/{proc.pid}/clear_refs").write_text("5")  # the server's peak starts again from here
        baseline = proc_status(proc.pid, "VmRSS")
        results = run_all(url, args, query_id, frames, make_bombs())
        rss = {"baseline": round(baseline, 1), "peak": round(proc_status(proc.pid, "VmHWM"), 1),
               "budget": MEMORY_BUDGET_MB}
        rss["growth"] = round(rss["peak"] - rss["baseline"], 1)
        report = summarise(results, args, url, rss)
    finally:
        proc.terminate()
        proc.wait(30)
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    socket.setdefaulttimeout(120)
    sys.exit(main())
