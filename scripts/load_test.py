"""Load test of the EchoTrack service on loopback: N concurrent WebSocket streams, bounded in frames
and time; reports p50 / p99 latency, dropped frames, throughput and the server's RSS over time.

    python scripts/load_test.py --model DIR --streams 1,4,8 --frames 500     # starts `echotrack serve`
    python scripts/load_test.py --fake --streams 8 --frames 200               # the fake engine: service overhead
    python scripts/load_test.py --url http://127.0.0.1:8000 --pid PID --streams 4

Each stream sends a frame, waits for its result, sends the next (``--fps 0``, lock-step: latency without
queueing), or sends at ``--fps`` regardless (the server drops what it cannot keep up with). With
``--model`` the bare engine's per-frame time on the same frame is measured first, so the service's
overhead at one stream is reported (``overhead_pct``). Only loopback URLs are accepted.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

LOOPBACK = ("127.0.0.1", "localhost", "::1")


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def test_frame(size_hw: tuple[int, int], seed: int = 0) -> bytes:
    """A JPEG frame with a few coloured boxes (deterministic)."""
    import cv2

    rng = np.random.default_rng(seed)
    rgb = rng.integers(60, 140, (*size_hw, 3), dtype=np.uint8)
    h, w = size_hw
    for colour in ((255, 0, 0), (0, 255, 0), (0, 0, 255)):
        x0, y0 = int(rng.integers(0, w // 2)), int(rng.integers(0, h // 2))
        rgb[y0 : y0 + h // 4, x0 : x0 + w // 5] = colour
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
    return buf.tobytes()


async def _one_stream(url: str, query_id: str, frame: bytes, frames: int, fps: float, deadline: float,
                      api_key: str | None) -> dict:
    from clients.client import AsyncEchoTrackClient

    client_latency, server_latency, dropped, errors = [], [], 0, 0
    sent_at: dict[int, float] = {}
    async with AsyncEchoTrackClient(url, api_key=api_key) as client:
        stream = await client.stream([query_id])
        async with stream:
            got_result = asyncio.Event()

            async def sender() -> None:
                for i in range(frames):
                    if time.monotonic() > deadline:
                        break
                    sent_at[i] = time.perf_counter()
                    await stream.send_frame(frame)
                    if fps > 0:
                        await asyncio.sleep(1 / fps)
                    else:
                        await got_result.wait()
                        got_result.clear()
                await stream.send_control({"type": "end"})

            task = asyncio.create_task(sender())
            while True:
                message = await stream.receive()
                if message["type"] == "end":
                    break
                if message["type"] in ("tracks", "error") and message.get("frame") is not None:
                    client_latency.append((time.perf_counter() - sent_at[message["frame"]]) * 1000)
                    dropped += len(message.get("dropped", []))
                    if message["type"] == "tracks":
                        server_latency.append(message["latency_ms"])
                    else:
                        errors += 1
                    got_result.set()
            await task
    return {"client_ms": client_latency, "server_ms": server_latency, "dropped": dropped, "errors": errors,
            "sent": len(sent_at)}


async def run_load(url: str, audio: bytes, streams: int, frames: int, fps: float = 0.0, timeout_s: float = 60.0,
                   size_hw: tuple[int, int] = (192, 320), pid: int | None = None, api_key: str | None = None,
                   rss_every_s: float = 0.5) -> dict:
    """Run ``streams`` concurrent streams of ``frames`` frames each; the report as a dict."""
    from clients.client import AsyncEchoTrackClient

    host = urlparse(url).hostname
    if host not in LOOPBACK:
        raise ValueError(f"the load test only targets loopback servers, got host {host!r}")
    async with AsyncEchoTrackClient(url, api_key=api_key) as client:
        query_id = (await client.create_query(audio)).query_id
    frame = test_frame(size_hw)
    rss: list[tuple[float, float]] = []
    start = time.monotonic()
    deadline = start + timeout_s

    async def sample_rss() -> None:
        while pid is not None:
            value = rss_mb(pid)
            if value is not None:
                rss.append((round(time.monotonic() - start, 2), round(value, 1)))
            await asyncio.sleep(rss_every_s)

    sampler = asyncio.create_task(sample_rss())
    try:
        results = await asyncio.wait_for(
            asyncio.gather(*(_one_stream(url, query_id, frame, frames, fps, deadline, api_key)
                             for _ in range(streams))), timeout_s + 30)
    finally:
        sampler.cancel()
    elapsed = time.monotonic() - start
    client_ms = np.array([v for r in results for v in r["client_ms"]] or [np.nan])
    server_ms = np.array([v for r in results for v in r["server_ms"]] or [np.nan])
    processed = sum(len(r["server_ms"]) for r in results)
    report = {
        "streams": streams, "frames_per_stream": frames, "fps": fps, "frame_hw": list(size_hw),
        "sent": sum(r["sent"] for r in results), "processed": processed,
        "dropped": sum(r["dropped"] for r in results), "errors": sum(r["errors"] for r in results),
        "elapsed_s": round(elapsed, 2), "throughput_fps": round(processed / elapsed, 2),
        "client_latency_ms": {"p50": _pct(client_ms, 50), "p99": _pct(client_ms, 99)},
        "server_latency_ms": {"p50": _pct(server_ms, 50), "p99": _pct(server_ms, 99)},
    }
    if rss:
        first, peak = rss[0][1], max(v for _, v in rss)
        report["rss_mb"] = {"first": first, "last": rss[-1][1], "peak": peak,
                            "growth_pct": round(100 * (rss[-1][1] - first) / first, 1), "samples": rss}
    return report


def _pct(values: np.ndarray, q: float) -> float:
    return round(float(np.nanpercentile(values, q)), 2) if np.isfinite(values).any() else float("nan")


def bare_engine_ms(model_dir: str, size_hw: tuple[int, int], audio: bytes, frames: int = 50, threads: int = 2,
                   spin: bool = False) -> float:
    """Median per-frame time of ``Engine.step`` (decode included) on the load test's frame, with the
    server's spinning setting (``ECHOTRACK_SPIN``, off by default)."""
    from echotrack.audio import load_audio
    from echotrack.engine import Engine
    from echotrack.preprocess import decode_image

    engine = Engine(model_dir, threads=threads, spin=spin)
    session = engine.new_stream()
    session.add_query("q", engine.encode_query(load_audio(audio, 16000)))
    frame = test_frame(size_hw)
    times = []
    for _ in range(frames):
        t0 = time.perf_counter()
        session.step(decode_image(frame))
        times.append((time.perf_counter() - t0) * 1000)
    return round(float(np.median(times[min(5, frames // 5):])), 2)


def _start_server(args: argparse.Namespace, port: int) -> subprocess.Popen:
    env = dict(os.environ, ECHOTRACK_MAX_STREAMS=str(max(args.streams_list) + 1),
               ECHOTRACK_SPIN="1" if args.spin else "0")
    if args.fake:
        code = (f"import sys, uvicorn; sys.path.insert(0, {str(ROOT)!r}); from service.app import create_app; "
                "from service.testing import FakeEngine; "
                f"uvicorn.run(create_app(engine=FakeEngine(delay_s={args.fake_delay_s!r})), host='127.0.0.1', "
                f"port={port}, log_level='warning')")
        cmd = [sys.executable, "-c", code]
    else:
        cmd = [sys.executable, "-m", "echotrack.cli", "serve", "--model", args.model, "--port", str(port),
               "--threads", str(args.threads)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env)
    import httpx

    for _ in range(300):
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with code {proc.returncode}")
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the server did not become ready in 60 s")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    target = p.add_mutually_exclusive_group(required=True)
    target.add_argument("--url", help="a running loopback server")
    target.add_argument("--model", help="start `echotrack serve --model DIR` on a free loopback port")
    target.add_argument("--fake", action="store_true", help="start a server on the fake engine")
    p.add_argument("--pid", type=int, default=None, help="server pid for RSS (with --url)")
    p.add_argument("--streams", default="1,4,8", help="comma-separated concurrent stream counts")
    p.add_argument("--frames", type=int, default=100, help="frames per stream")
    p.add_argument("--fps", type=float, default=0.0, help="send rate per stream; 0 = lock-step")
    p.add_argument("--timeout-s", type=float, default=120.0, help="time bound of each run")
    p.add_argument("--size", default="192x320", help="frame HxW")
    p.add_argument("--audio", default=None, help="spoken query file (default: a 1 s tone)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--spin", action="store_true", help="serve with ECHOTRACK_SPIN=1 (and time the bare engine so)")
    p.add_argument("--fake-delay-s", type=float, default=0.01, help="per-frame time of the fake engine")
    p.add_argument("--api-key", default=os.environ.get("ECHOTRACK_API_KEY"))
    p.add_argument("--out", default=None, help="write the reports as JSON here")
    args = p.parse_args(argv)
    args.streams_list = [int(s) for s in args.streams.split(",")]
    size_hw = tuple(int(v) for v in args.size.lower().split("x"))
    from service.testing import free_port, wav_bytes

    audio = Path(args.audio).read_bytes() if args.audio else wav_bytes(1.0)
    proc, url, pid = None, args.url, args.pid
    reports = {"spin": args.spin}
    if args.model:
        reports["bare_engine_ms"] = bare_engine_ms(args.model, size_hw, audio, threads=args.threads,
                                                   spin=args.spin)
    try:
        if url is None:
            port = free_port()
            proc = _start_server(args, port)
            url, pid = f"http://127.0.0.1:{port}", proc.pid
        for n in args.streams_list:
            report = asyncio.run(run_load(url, audio, n, args.frames, args.fps, args.timeout_s, size_hw, pid,
                                          args.api_key))
            if n == 1 and "bare_engine_ms" in reports:
                bare = reports["bare_engine_ms"]
                report["overhead_pct"] = round(100 * (report["client_latency_ms"]["p50"] - bare) / bare, 1)
            key, repeat = f"streams_{n}", 2  # a count repeated (--streams 8,8): streams_8, streams_8_run2, ...
            while key in reports:
                key, repeat = f"streams_{n}_run{repeat}", repeat + 1
            reports[key] = report
            brief = {k: v for k, v in report.items() if k != "rss_mb"}
            brief["rss_mb"] = {k: v for k, v in report.get("rss_mb", {}).items() if k != "samples"}
            print(json.dumps(brief))
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(10)
    if args.out:
        Path(args.out).write_text(json.dumps(reports, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
