"""schemathesis against daemon/openapi.yaml: valid and invalid inputs, with and without the token.

No request may give a 5xx, and every answer must be one the spec documents (status code,
content type, and body schema for JSON). The API runs on a real port in a thread of its own.
"""
from __future__ import annotations

import asyncio
import threading
from pathlib import Path

import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (content_type_conformance, response_schema_conformance,
                                               status_code_conformance)

from sublayer.daemon.api import start_api
from test_api_standin import StandInDaemon, standin_config

SPEC = Path(__file__).resolve().parents[1] / "daemon" / "openapi.yaml"
TOKEN = "fuzz-token"
SCHEMA = schemathesis.openapi.from_path(SPEC)
OPERATIONS = [op.ok() for op in SCHEMA.get_all_operations()]
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


@pytest.fixture(scope="module")
def base_url(tmp_path_factory):
    state = tmp_path_factory.mktemp("fuzz")
    ready = threading.Event()
    box: dict = {}

    def serve() -> None:
        loop = asyncio.new_event_loop()
        box["loop"] = loop

        async def main() -> None:
            daemon = StandInDaemon(standin_config(str(state), token=TOKEN))
            daemon.advance()
            box["runner"] = await start_api(daemon, daemon.config)
            box["port"] = box["runner"].addresses[0][1]
            ready.set()

        loop.run_until_complete(main())
        loop.run_forever()
        loop.run_until_complete(box["runner"].cleanup())
        loop.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    assert ready.wait(10)
    yield f"http://127.0.0.1:{box['port']}"
    box["loop"].call_soon_threadsafe(box["loop"].stop)
    thread.join(10)


# invalid inputs only exist for operations that take some
CASES = [(op, mode) for op in OPERATIONS for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE)
         if mode is GenerationMode.POSITIVE or len(op.query) + len(op.path_parameters) + len(op.body)]


@pytest.mark.parametrize("authorised", [True, False], ids=["token", "no-token"])
@pytest.mark.parametrize("operation, mode", CASES, ids=lambda v: v.value if isinstance(v, GenerationMode)
                         else f"{v.method.upper()} {v.path}")
def test_no_server_errors(base_url, operation, mode, authorised):
    session = requests.Session()
    headers = {"X-Api-Key": TOKEN} if authorised else {}

    @settings(max_examples=8, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(case=operation.as_strategy(generation_mode=mode))
    def run(case):
        # the client may add its own bad headers; ours only decide whether the token is there
        case.headers = {k: v for k, v in (case.headers or {}).items()
                        if k.lower() not in ("x-api-key", "authorization")}
        response = case.call(base_url=base_url, session=session, headers=headers, timeout=10)
        assert response.status_code < 500, (case.method, case.formatted_path, response.text[:300])
        case.validate_response(response, checks=CHECKS)

    run()
