"""Clients survive a worker that dies mid-stream (issue 44, item 11): the connection is dropped from the
server side without a close frame; the client raises a clean StreamLost and reopens the stream with
backoff, re-sending its queries (the URL's ids and the in-band query)."""

from __future__ import annotations

import asyncio

import pytest

from clients.client import AsyncEchoTrackClient, EchoTrackClient, StreamLost, UnreachableError
from service.app import create_app
from service.limits import ABORT_KEY
from service.settings import Settings
from service.stream_session import StreamHandler
from service.testing import GREEN, RED, FakeEngine, frame_bytes, free_port, serve_in_thread, wav_bytes

FRAME = frame_bytes({RED: (0, 0, 10, 10), GREEN: (20, 20, 30, 30)})


@pytest.fixture
def dying_server(monkeypatch):
    """A live server whose first stream's connection is dropped (a TCP reset, as when its worker dies)
    when frame 2 arrives; later streams are served normally."""
    died = []
    frame = StreamHandler._frame

    async def dying(self, item, dropped):
        if item[0] == 2 and not died:
            died.append(item[0])
            self.ws.scope[ABORT_KEY]()
            return
        await frame(self, item, dropped)

    monkeypatch.setattr(StreamHandler, "_frame", dying)
    with serve_in_thread(create_app(Settings(), engine=FakeEngine())) as url:
        yield url


def test_the_client_reconnects_with_backoff_and_resends_its_queries(dying_server):
    with EchoTrackClient(dying_server) as client:
        red = client.create_query(wav_bytes(1.0)).query_id
        with client.stream([red], audio=wav_bytes(1.1), reconnect=5, backoff_s=0.05) as stream:
            queries = list(stream.query_ids)
            assert len(queries) == 2
            for _ in range(2):
                stream.send_frame(FRAME)
                assert stream.receive(timeout_s=10)["type"] == "tracks"
            stream.send_frame(FRAME)  # frame 2: the worker dies
            with pytest.raises(StreamLost) as lost:
                stream.receive(timeout_s=10)
            assert lost.value.code == 1006 and lost.value.reconnected
            assert stream.reconnects == 1 and stream.query_ids == queries  # both queries again
            stream.send_frame(FRAME)
            message = stream.receive(timeout_s=10)
            assert message["frame"] == 0 and set(message["results"]) == set(queries)
            assert all(tracks[0]["track_id"] for tracks in message["results"].values())
            assert list(stream.end())[-1]["type"] == "end"


def test_without_reconnect_the_loss_is_a_clean_error_and_reconnect_is_a_call(dying_server):
    with EchoTrackClient(dying_server) as client, client.stream(text=None, backoff_s=0.05) as stream:
        for _ in range(3):
            stream.send_frame(FRAME)
        with pytest.raises(StreamLost) as lost:
            for _ in range(3):
                stream.receive(timeout_s=10)
        assert not lost.value.reconnected and "stream lost" in str(lost.value)
        stream.reconnect(5)
        stream.send_frame(FRAME)
        assert stream.receive(timeout_s=10)["frame"] == 0


def test_reconnecting_to_a_server_that_is_gone_gives_up_cleanly():
    port = free_port()
    with serve_in_thread(create_app(Settings(), engine=FakeEngine()), port=port) as url:
        client = EchoTrackClient(url)
        stream = client.stream(backoff_s=0.01)
    with pytest.raises(UnreachableError):  # the server stopped: every attempt is refused
        stream.reconnect(3)
    client.close()


def test_the_async_client_raises_stream_lost_and_reconnects(dying_server):
    async def main():
        async with AsyncEchoTrackClient(dying_server) as client:
            stream = await client.stream(audio=wav_bytes(1.0))
            first = list(stream.query_ids)
            for _ in range(3):
                await stream.send_frame(FRAME)
            with pytest.raises(StreamLost):
                for _ in range(3):
                    await stream.receive()
            await stream.reconnect(5)
            assert stream.query_ids == first and stream.reconnects == 1
            await stream.send_frame(FRAME)
            assert (await stream.receive())["frame"] == 0
            await stream.close()

    asyncio.run(main())
