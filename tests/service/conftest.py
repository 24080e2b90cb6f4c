"""Fixtures of the service tests: the fake engine (service/testing.py), encoded test media, apps."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from service.testing import FakeEngine, wav_bytes


@pytest.fixture
def make_client():
    """``make_client(**settings)`` -> a started TestClient on a fake-engine app (closed at teardown);
    ``query_kind="text"`` serves a fake text-mode model, ``grow`` widens its boxes (``FakeEngine``)."""
    clients = []

    def make(delay_s: float = 0.0, query_kind: str = "hubert", grow: float = 0.0, **settings) -> TestClient:
        engine = FakeEngine(delay_s=delay_s, query_kind=query_kind, grow=grow)
        client = TestClient(create_app(Settings(**settings), engine=engine))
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
def text_client(make_client) -> TestClient:
    """The app on a fake text-mode model (written queries refer to the colour they name)."""
    return make_client(query_kind="text")


@pytest.fixture
def post_query():
    """``post_query(client, duration_s=1.0) -> query_id``."""
    return _post_query


@pytest.fixture
def post_text_query():
    """``post_text_query(client, text) -> query_id``."""
    return _post_text_query


def _post_query(client: TestClient, duration_s: float = 1.0) -> str:
    response = client.post("/v1/queries", files={"audio": ("q.wav", wav_bytes(duration_s), "audio/wav")})
    assert response.status_code == 201, response.text
    return response.json()["query_id"]


def _post_text_query(client: TestClient, text: str) -> str:
    response = client.post("/v1/queries", data={"text": text})
    assert response.status_code == 201, response.text
    return response.json()["query_id"]
