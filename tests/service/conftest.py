"""Fixtures of the service tests: the fake engine (service/testing.py), encoded test media, apps."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from service.testing import FakeEngine, wav_bytes


@pytest.fixture
def make_client():
    """``make_client(**settings)`` -> a started TestClient on a fake-engine app (closed at teardown)."""
    clients = []

    def make(delay_s: float = 0.0, **settings) -> TestClient:
        client = TestClient(create_app(Settings(**settings), engine=FakeEngine(delay_s=delay_s)))
        client.__enter__()
        clients.append(client)
        return client

    yield make
    for client in clients:
        client.__exit__(None, None, None)


@pytest.fixture
def client(make_client) -> TestClient:
    return make_client()


@pytest.fixture
def post_query():
    """``post_query(client, duration_s=1.0) -> query_id``."""
    return _post_query


def _post_query(client: TestClient, duration_s: float = 1.0) -> str:
    response = client.post("/v1/queries", files={"audio": ("q.wav", wav_bytes(duration_s), "audio/wav")})
    assert response.status_code == 201, response.text
    return response.json()["query_id"]
