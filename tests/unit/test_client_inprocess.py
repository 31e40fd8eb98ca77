"""The client over the real app in-process, through an injected http_client (no socket):
``TestClient(app)`` for the sync client, ``httpx.ASGITransport(app=app)`` for the async one."""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import httpx
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

import client
from service import Settings, create_app

TOO_SHORT = {"path": {"points_m": [[0.0, 0.0], [0.0, -0.005]]}}  # less than one segment


@pytest.fixture
def app(tmp_path: Path) -> FastAPI:
    return create_app(Settings(db_path=tmp_path / "designs.sqlite3", workers=1,
                               max_body_bytes=4096))


@pytest.fixture
def api(app: FastAPI) -> Iterator[client.DesignClient]:
    with TestClient(app) as test_client, client.DesignClient(
        "http://testserver", http_client=test_client
    ) as design_client:
        yield design_client


@pytest.fixture
async def async_api(app: FastAPI) -> AsyncIterator[client.AsyncDesignClient]:
    async with app.router.lifespan_context(app), httpx.AsyncClient(
        transport=httpx.ASGITransport(app=app)
    ) as http, client.AsyncDesignClient("http://testserver", http_client=http) as api:
        yield api


def test_sync_client_through_testclient_lists_and_maps_errors(
    api: client.DesignClient,
) -> None:
    assert api.list_designs().items == []
    with pytest.raises(client.NotFoundError) as info:
        api.get_design("missing")
    assert info.value.problem.instance == "/v1/designs/missing"
    with pytest.raises(client.InvalidProblemError) as invalid:
        api.design({**TOO_SHORT, "tentacle": {"raduis_m": 0.001}})  # a typo in a field name
    assert [e.loc for e in invalid.value.errors] == [["body", "tentacle", "raduis_m"]]


def test_status_without_its_own_class_is_a_plain_status_error(api: client.DesignClient) -> None:
    huge = {"path": {"points_m": [[0.0, -0.001 * i] for i in range(1000)]}}
    with pytest.raises(client.APIStatusError) as info:
        api.design(huge)
    assert type(info.value) is client.APIStatusError
    assert info.value.status_code == 413 and info.value.problem.status == 413


async def test_async_client_through_asgi_transport_maps_the_problem(
    async_api: client.AsyncDesignClient,
) -> None:
    with pytest.raises(client.InvalidProblemError) as info:
        await async_api.design(TOO_SHORT)
    assert info.value.title == "Invalid design problem"
    assert info.value.errors and info.value.errors[0].loc[0] == "body"
    assert (await async_api.list_designs(limit=5)).next_cursor is None
