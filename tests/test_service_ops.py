"""What an operator sees (issue 11, finding 10): one access-log line per request without
its body, Prometheus ``/metrics`` that prometheus-client's parser reads, ``dchm
--version``, an optional bearer token on every route but ``/health``, and Swagger UI
served without a CDN."""

from __future__ import annotations

import logging

import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

import dchm
from dchm.cli import main as cli_main
from service.core.config import Settings
from service.main import create_app


def client(**settings: object) -> TestClient:
    return TestClient(create_app(Settings(**{"no_model": True, **settings})))


def test_version_flag(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli_main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"dchm {dchm.__version__}"


def test_every_request_logs_one_line_without_its_body(caplog: pytest.LogCaptureFixture) -> None:
    secret = "calibration-secret-4711"
    with client() as c, caplog.at_level(logging.INFO, logger="dchm.access"):
        c.get("/health")
        c.put("/scenes/s", json={"calibration": secret})
        c.post("/detect", files=[("calibration", ("c.json", secret.encode(), "text/plain"))])
        c.get("/nowhere?token=abc")
    lines = [r.getMessage() for r in caplog.records if r.name == "dchm.access"]
    assert len(lines) == 4
    assert '"GET /health" 200' in lines[0]
    assert '"PUT /scenes/s" 422' in lines[1]
    assert '"POST /detect" 422' in lines[2]
    assert '"GET /nowhere" 404' in lines[3]
    assert all(secret not in line and "abc" not in line for line in lines)
    assert all(line.rstrip().endswith("ms") for line in lines)


def _samples(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_metrics_parse_and_count_routes_statuses_refusals_and_queue() -> None:
    with client(workers=1, max_queue=0) as c:
        c.get("/health")
        c.put("/scenes/bad id", json={})
        rt = c.app.state.runtime
        assert rt.admission.try_enter()
        try:
            assert c.post("/detect", files=[("x", ("x", b"x", "a/b"))]).status_code == 503
            text = c.get("/metrics").text
        finally:
            rt.admission.leave()
    s = _samples(text)
    assert s[("dchm_requests_total", (("method", "GET"), ("route", "/health"),
                                      ("status", "200")))] == 1
    assert s[("dchm_requests_total", (("method", "PUT"), ("route", "/scenes/{scene_id}"),
                                      ("status", "422")))] == 1
    assert s[("dchm_refusals_total", (("reason", "busy"),))] == 1
    assert s[("dchm_refusals_total", (("reason", "invalid"),))] == 1
    assert s[("dchm_queue", (("state", "in_flight"),))] == 1
    assert s[("dchm_queue_capacity", ())] == 1
    assert ("dchm_request_seconds_count", (("route", "/health"),)) in s


def test_metrics_record_detection_stages(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from dchm.datasets import Dataset
    from dchm.imageio import encode_image
    from dchm.simulation import SceneConfig, write_scene

    write_scene(tmp_path / "s", SceneConfig(cameras=2, people=2, frames=1, width=160,
                                            height=90, seed=3))
    ds = Dataset.open(tmp_path / "s")
    files = [("calibration", ("c.json", ds.calibration.to_json().encode(), "application/json"))]
    files += [(n, (f"{n}.png", encode_image(im, ".png"), "image/png"))
              for n, im in ds.load_frame(ds.frames[0]).images.items()]
    with client() as c:
        assert c.post("/detect", files=files, data={"depth": "cardboard"}).status_code == 200
        s = _samples(c.get("/metrics").text)
    for stage in ("decode", "segment", "total"):
        assert s[("dchm_stage_seconds_count", (("stage", stage),))] == 1


def test_bearer_token_guards_every_route_but_health() -> None:
    with client(auth_token="s3cret") as c:
        assert c.get("/health").status_code == 200
        for method, path in (("GET", "/scenes"), ("GET", "/metrics"), ("GET", "/ready"),
                             ("GET", "/openapi.json"), ("GET", "/docs"),
                             ("POST", "/detect"), ("PUT", "/scenes/x"),
                             ("DELETE", "/scenes/x")):
            r = c.request(method, path)
            assert r.status_code == 401, (method, path)
            assert r.headers["www-authenticate"] == "Bearer"
            assert c.request(method, path, headers={"Authorization": "Bearer wrong"}
                             ).status_code == 401
        ok = {"Authorization": "Bearer s3cret"}
        assert c.get("/scenes", headers=ok).json() == {"scenes": []}
        assert c.get("/metrics", headers=ok).status_code == 200
    with client() as c:  # no token set: open
        assert c.get("/scenes").status_code == 200


def test_swagger_ui_is_served_without_a_cdn() -> None:
    with client() as c:
        page = c.get("/docs")
        assert page.status_code == 200
        assert "cdn" not in page.text.lower() and "https://" not in page.text
        assert "/docs/static/swagger-ui-bundle.js" in page.text
        js = c.get("/docs/static/swagger-ui-bundle.js")
        assert js.status_code == 200 and len(js.content) > 100_000
        assert c.get("/docs/static/swagger-ui.css").status_code == 200
        assert c.get("/redoc").status_code == 404  # ReDoc would load from a CDN


def test_openapi_says_what_the_service_answers() -> None:
    """Every documented 422 is ``{"detail": str}`` (as answered), the refusals the
    middleware gives are documented, the bodies have examples, and a 405 lists the methods
    of every route on that path."""
    with client() as c:
        spec = c.get("/openapi.json").json()
        assert "HTTPValidationError" not in spec["components"]["schemas"]
        for path, ops in spec["paths"].items():
            for method, op in ops.items():
                r422 = op["responses"].get("422")
                if r422:
                    assert r422["content"]["application/json"]["schema"] == {
                        "$ref": "#/components/schemas/ErrorResponse"}, (path, method)
        detect = spec["paths"]["/detect"]["post"]
        assert {"400", "401", "408", "413", "415", "422", "503"} <= set(detect["responses"])
        put = spec["paths"]["/scenes/{scene_id}"]["put"]
        assert {"400", "408", "409", "415", "503"} <= set(put["responses"])
        assert put["requestBody"]["content"]["application/json"]["example"]["calibration"]
        r = c.get("/scenes/bad id")
        assert r.status_code == 422 and isinstance(r.json()["detail"], str)
        r = c.request("PATCH", "/scenes/x")
        assert r.status_code == 405
        assert r.headers["allow"] == "DELETE, GET, PUT"


def test_live_page_routes_take_the_token_as_a_query_parameter() -> None:
    """A browser's EventSource and <img> cannot send headers: the live page's GETs may
    carry ?token=, every other route still needs the header."""
    with client(auth_token="s3cret") as c:
        assert c.put("/scenes/x", json={}, headers={"Authorization": "Bearer s3cret"}
                     ).status_code == 422               # reaches validation: authorised
        assert c.get("/scenes/x/view").status_code == 401
        assert c.get("/scenes/x/view?token=wrong").status_code == 401
        assert c.get("/scenes/x/view?token=s3cret").status_code != 401
        assert c.get("/scenes/x/events?token=s3cret&limit=1&timeout=0.1").status_code != 401
        assert c.get("/scenes?token=s3cret").status_code == 401        # not a page route
        assert c.get("/metrics?token=s3cret").status_code == 401
        assert c.put("/scenes/x/view?token=s3cret", json={}).status_code == 401
    page = (__import__("pathlib").Path(__file__).resolve().parents[1] / "service" / "static"
            / "view.html").read_text()
    # The page's event stream (an EventSource) carries the token in its URL; its fetches
    # send the header (tests/test_view_page.py).
    assert "/events` + (TOKEN ? `?token=${encodeURIComponent(TOKEN)}`" in page
