"""Access and abuse: the optional API token, CORS, upload names, and the resource limits
(queue length, batch size, run duration)."""

from __future__ import annotations

import csv
import hmac
import io
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pydantic
import pytest
from fastapi.testclient import TestClient
from pydantic import SecretStr

from progvalve_server.config import Settings
from progvalve_server.main import create_app
from progvalve_server.security import (
    clean_label,
    content_disposition,
    neutralise_csv,
    safe_cell,
    safe_filename,
)
from tests.server.conftest import (
    DEFAULT_CSV,
    LONG,
    SHORT,
    make_settings,
    snapshot,
    wait_batch,
    wait_run,
)
from tests.waiting import wait_status

TOKEN = "s3cret-Token_42"


def app_client(tmp_path: Path, **overrides: Any) -> TestClient:
    return TestClient(create_app(make_settings(tmp_path, scene=False, **overrides)))


@pytest.fixture
def guarded(tmp_path: Path) -> Iterator[TestClient]:
    with app_client(tmp_path, api_token=TOKEN) as c:
        yield c


# ------------------------------------------------------------------------------- token

MUTATING: list[tuple[str, str, dict[str, Any]]] = [
    ("POST", "/api/runs", {"json": SHORT}),
    ("POST", "/api/batches", {"json": {"sweep": {"payload_kg": [0]}}}),
    ("POST", "/api/flowmaps", {"files": {"file": ("m.csv", DEFAULT_CSV)}}),
    ("DELETE", "/api/flowmaps/{fm}", {}),
    ("POST", "/api/runs/run-x/cancel", {}),
    ("DELETE", "/api/runs/run-x", {}),
    ("POST", "/api/batches/batch-x/cancel", {}),
    ("PUT", "/api/runs", {}),
    ("PATCH", "/api/flowmaps/{fm}", {}),
]


@pytest.mark.parametrize(
    "header",
    [None, "Bearer wrong", f"Basic {TOKEN}", "Bearer", f"bearer {TOKEN}x", TOKEN],
    ids=["none", "wrong", "basic-scheme", "empty", "longer", "no-scheme"],
)
def test_mutating_requests_need_the_token(guarded: TestClient, header: str | None) -> None:
    fm = guarded.get("/api/flowmaps").json()[0]["id"]
    before = snapshot(guarded)
    headers = {} if header is None else {"Authorization": header}
    for method, path, kwargs in MUTATING:
        r = guarded.request(method, path.format(fm=fm), headers=headers, **kwargs)
        assert r.status_code == 401, (method, path, r.text)
        assert r.headers["www-authenticate"].startswith("Bearer")
        assert "Authorization: Bearer <token>" in r.json()["detail"]
    assert snapshot(guarded) == before


def test_reads_stay_open_and_the_right_token_writes(guarded: TestClient) -> None:
    health = guarded.get("/api/health").json()
    assert health["auth"] is True
    for path in ("/api/flowmaps", "/api/runs", "/api/batches", "/openapi.json", "/docs"):
        assert guarded.get(path).status_code == 200, path
    auth = {"Authorization": f"Bearer {TOKEN}"}
    rid = guarded.post("/api/runs", json=SHORT, headers=auth).json()["id"]
    assert guarded.get(f"/api/runs/{rid}").status_code == 200
    r = guarded.post("/api/flowmaps", files={"file": ("m.csv", DEFAULT_CSV)}, headers=auth)
    assert r.status_code == 201
    assert guarded.delete(f"/api/flowmaps/{r.json()['id']}", headers=auth).status_code == 204
    assert guarded.post(f"/api/runs/{rid}/cancel", headers=auth).status_code in (202, 409)


def test_token_is_checked_before_the_body_is_read(guarded: TestClient) -> None:
    huge = b"#" * (3 * 1024 * 1024)
    r = guarded.post("/api/flowmaps", files={"file": ("huge.csv", huge)})
    assert r.status_code == 401  # not 413: an anonymous client cannot make us read 3 MB


def test_token_comparison_is_constant_time(
    guarded: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[tuple[bytes, bytes]] = []
    compare = hmac.compare_digest

    def spy(a: bytes, b: bytes) -> bool:
        calls.append((a, b))
        return compare(a, b)

    monkeypatch.setattr(hmac, "compare_digest", spy)
    assert guarded.post("/api/runs", json=SHORT, headers={"Authorization": "Basic x"}).status_code
    assert calls == [(b"x", TOKEN.encode())]


def test_openapi_documents_the_token_on_mutating_operations(guarded: TestClient) -> None:
    doc = guarded.get("/openapi.json").json()
    assert doc["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
    post = doc["paths"]["/api/runs"]["post"]
    assert post["security"] == [{"bearer": []}] and "401" in post["responses"]
    assert "security" not in doc["paths"]["/api/runs"]["get"]


def test_without_a_token_everything_is_open(client: TestClient) -> None:
    assert client.get("/api/health").json()["auth"] is False
    assert client.post("/api/runs", json={**SHORT, "duration_s": 0.5}).status_code == 202
    doc = client.get("/openapi.json").json()
    assert "securitySchemes" not in doc.get("components", {})


def test_empty_token_setting_means_no_token(tmp_path: Path) -> None:
    with app_client(tmp_path, api_token="") as c:
        assert c.get("/api/health").json()["auth"] is False


# ---------------------------------------------------------------------- cross-site writes

EVIL = "https://evil.example"
BROWSER_CROSS_SITE = {"Origin": EVIL, "Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "no-cors"}
"""What a browser adds to a form or ``fetch(..., {mode: "no-cors"})`` posted by a foreign page."""


def _cross_site_requests(c: TestClient, headers: dict[str, str]) -> list[Any]:
    """The simple (preflight-free) requests a foreign page can make a browser send."""
    rid = c.post("/api/runs", json=LONG).json()["id"]
    bid = c.post("/api/batches", json={"base": LONG, "sweep": {"seed": [1]}})
    bid = bid.json()["id"]
    fm = c.get("/api/flowmaps").json()[0]["id"]
    before = snapshot(c)
    answers = [
        c.post(
            "/api/flowmaps",
            files={"file": ("x.csv", DEFAULT_CSV)},
            data={"name": "planted"},
            headers=headers,
        ),
        c.post(
            f"/api/runs/{rid}/cancel",
            content=b"a=1",
            headers={**headers, "Content-Type": "application/x-www-form-urlencoded"},
        ),
        c.post(
            f"/api/batches/{bid}/cancel",
            content=b"x",
            headers={**headers, "Content-Type": "text/plain"},
        ),
        c.post(
            "/api/runs",
            content=b'{"duration_s": 1}',
            headers={**headers, "Content-Type": "text/plain"},
        ),
        c.delete(f"/api/flowmaps/{fm}", headers=headers),
        c.delete(f"/api/runs/{rid}", headers=headers),
    ]
    assert snapshot(c) == before  # nothing stored, nothing cancelled, nothing deleted
    for rec in before["runs"]:
        assert rec["status"] in ("queued", "running")
    for r in (c.post(f"/api/runs/{rid}/cancel"), c.post(f"/api/batches/{bid}/cancel")):
        assert r.status_code in (202, 409)
    return answers


@pytest.mark.parametrize("token", [None, TOKEN], ids=["no-token", "token"])
@pytest.mark.parametrize(
    "headers",
    [
        BROWSER_CROSS_SITE,
        {"Origin": EVIL},  # an older browser: Origin only
        {"Sec-Fetch-Site": "cross-site"},  # a browser that hides the Origin
        {"Sec-Fetch-Site": "same-site", "Origin": "http://localhost:9999"},  # another port
        {"Origin": "null", "Sec-Fetch-Site": "cross-site"},  # a sandboxed frame or file://
    ],
    ids=["fetch-metadata", "origin", "sec-fetch-only", "same-site", "null-origin"],
)
def test_cross_site_writes_are_refused(
    tmp_path: Path, token: str | None, headers: dict[str, str]
) -> None:
    with app_client(tmp_path, api_token=token, workers=1) as c:
        owner = {"Authorization": f"Bearer {TOKEN}"} if token else {}
        c.headers.update(owner)  # the owner's own client (not a browser) may write
        answers = _cross_site_requests(c, headers)
        for r in answers:
            assert r.status_code == 403, (r.request.method, r.request.url, r.text)
            assert "cross-site request refused" in r.json()["detail"]


def test_cross_site_refusal_comes_before_the_token_and_the_body(guarded: TestClient) -> None:
    huge = b"#" * (3 * 1024 * 1024)
    r = guarded.post(
        "/api/flowmaps", files={"file": ("huge.csv", huge)}, headers=BROWSER_CROSS_SITE
    )
    assert r.status_code == 403


def test_same_origin_pages_and_plain_clients_write(tmp_path: Path) -> None:
    with app_client(tmp_path) as c:
        own = {"Origin": "http://testserver", "Sec-Fetch-Site": "same-origin"}
        assert (
            c.post("/api/flowmaps", files={"file": ("a.csv", DEFAULT_CSV)}, headers=own).status_code
            == 201
        )
        explicit_port = {"Origin": "http://testserver:80"}
        assert c.post("/api/runs", json={"duration_s": 0.5}, headers=explicit_port).status_code in (
            202,
        )
        typed = {"Sec-Fetch-Site": "none"}  # the user typed or bookmarked the URL
        assert c.post("/api/runs", json={"duration_s": 0.5}, headers=typed).status_code == 202
        assert c.post("/api/runs", json={"duration_s": 0.5}).status_code == 202  # curl, httpx
        # reads stay open to every origin (CORS decides what a foreign page may see)
        assert c.get("/api/runs", headers=BROWSER_CROSS_SITE).status_code == 200


def test_configured_cors_origins_may_write(tmp_path: Path) -> None:
    with app_client(tmp_path, cors_origins="https://lab.example") as c:
        lab = {"Origin": "https://lab.example", "Sec-Fetch-Site": "cross-site"}
        assert c.post("/api/runs", json={"duration_s": 0.5}, headers=lab).status_code == 202
        assert c.post("/api/runs", json=SHORT, headers=BROWSER_CROSS_SITE).status_code == 403


def test_openapi_documents_the_403(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    assert "403" in doc["paths"]["/api/runs"]["post"]["responses"]
    assert "403" not in doc["paths"]["/api/runs"]["get"]["responses"]


# -------------------------------------------------------------------------------- CORS


def test_cors_is_closed_by_default(client: TestClient) -> None:
    origin = {"Origin": "http://evil.example"}
    r = client.get("/api/runs", headers=origin)
    assert r.status_code == 200
    assert not any(k.startswith("access-control-") for k in r.headers)
    pre = client.options(
        "/api/runs",
        headers={**origin, "Access-Control-Request-Method": "POST"},
    )
    assert not any(k.startswith("access-control-") for k in pre.headers)


def test_cors_opens_to_the_configured_origins_only(tmp_path: Path) -> None:
    with app_client(
        tmp_path, cors_origins="http://localhost:5173, https://lab.example", api_token=TOKEN
    ) as c:
        ok = {
            "Origin": "https://lab.example",
            "Access-Control-Request-Method": "POST",
            "Access-Control-Request-Headers": "authorization, content-type",
        }
        pre = c.options("/api/runs", headers=ok)
        assert pre.status_code == 200
        assert pre.headers["access-control-allow-origin"] == "https://lab.example"
        assert "authorization" in pre.headers["access-control-allow-headers"].lower()
        # a 401 still carries CORS headers, so the browser shows the error
        r = c.post("/api/runs", json=SHORT, headers={"Origin": "https://lab.example"})
        assert r.status_code == 401
        assert r.headers["access-control-allow-origin"] == "https://lab.example"
        bad = c.get("/api/runs", headers={"Origin": "http://evil.example"})
        assert "access-control-allow-origin" not in bad.headers


# -------------------------------------------------------------------------- upload names


@pytest.mark.parametrize(
    ("name", "filename", "label"),
    [
        (None, "../../etc/passwd.csv", "passwd"),
        (None, "..\\..\\windows\\evil.csv", "evil"),
        (None, "C:\\catalogue\\Ventil X.csv", "Ventil X"),
        ("../../../x", "a.csv", "../../../x"),
        ("bad\x00name\r\nSet-Cookie: x=1", "a.csv", "badname Set-Cookie: x=1"),
        ("\u202eevil\u200b name", "a.csv", "evil name"),
        ("  ..  ", "..", "flowmap"),
        (None, ".csv", ".csv"),
        ("N" * 500, "a.csv", "N" * 200),
        ("Ölventil Ω 30 L/min", "a.csv", "Ölventil Ω 30 L/min"),
    ],
)
def test_upload_names_are_sanitised(
    client: TestClient, name: str | None, filename: str, label: str
) -> None:
    data = {} if name is None else {"name": name}
    r = client.post("/api/flowmaps", files={"file": (filename, DEFAULT_CSV)}, data=data)
    assert r.status_code == 201, r.text
    fm = r.json()
    assert fm["name"] == label
    csv = client.get(f"/api/flowmaps/{fm['id']}/csv")
    assert csv.status_code == 200 and csv.content == DEFAULT_CSV
    disposition = csv.headers["content-disposition"]
    assert disposition.isascii() and "\r" not in disposition and "\n" not in disposition
    plain = disposition.split('filename="', 1)[1].split('"', 1)[0]
    assert re.fullmatch(r"[A-Za-z0-9_-][A-Za-z0-9._-]*\.csv", plain), plain


def test_name_helpers() -> None:
    assert clean_label("a/b/../c\x07d") == "a/b/../cd"
    assert clean_label(None) == "" and clean_label("..") == ""
    assert safe_filename("../../etc/passwd") == "etc_passwd"
    assert safe_filename("Ölventil Ω 30 L/min") == "Olventil_30_L_min"
    assert safe_filename("...") == "download"
    assert len(safe_filename("x" * 1000)) == 100
    assert content_disposition("Ölventil.csv") == (
        "attachment; filename=\"Olventil.csv\"; filename*=UTF-8''%C3%96lventil.csv"
    )


# ----------------------------------------------------------------------- resource limits


def test_duration_limit_names_duration_s(tmp_path: Path) -> None:
    with app_client(tmp_path, max_duration_s=5.0) as c:
        before = snapshot(c)
        r = c.post("/api/runs", json={"duration_s": 5.5})
        assert r.status_code == 422
        item = r.json()["detail"][0]
        assert item["field"] == "duration_s" and item["loc"] == ["body", "duration_s"]
        assert "at most 5 s" in item["msg"]
        r = c.post("/api/batches", json={"base": {"duration_s": 6}, "sweep": {"seed": [1]}})
        assert r.json()["detail"][0]["loc"] == ["body", "base", "duration_s"]
        r = c.post("/api/batches", json={"sweep": {"duration_s": [1, 9]}})
        assert r.status_code == 422
        assert r.json()["detail"][0]["loc"] == ["body", "sweep", "duration_s"]
        assert snapshot(c) == before


def test_default_duration_limit_is_600_s(client: TestClient) -> None:
    r = client.post("/api/runs", json={"duration_s": 601})
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "duration_s"
    assert "at most 600 s" in r.json()["detail"][0]["msg"]


def test_batch_size_limit(tmp_path: Path) -> None:
    with app_client(tmp_path, max_batch_runs=10) as c:
        r = c.post("/api/batches", json={"sweep": {"seed": list(range(11))}})
        assert r.status_code == 422
        assert "expands to 11 runs, more than the limit of 10" in r.json()["detail"][0]["msg"]
    with pytest.raises(pydantic.ValidationError, match="max_batch_runs"):
        Settings(max_batch_runs=10_001)
    assert Settings(max_batch_runs=10_000).max_batch_runs == 10_000


def test_queue_limit_gives_429_and_stores_nothing(tmp_path: Path) -> None:
    with app_client(tmp_path, max_queued=3, workers=1) as c:
        first = c.post("/api/runs", json=LONG).json()["id"]  # occupies the worker
        wait_status(c, f"/api/runs/{first}", 30, statuses=("running",))
        queued = [c.post("/api/runs", json=LONG).json()["id"] for _ in range(3)]
        before = snapshot(c)
        r = c.post("/api/runs", json=SHORT)
        assert r.status_code == 429
        assert "3 runs are queued" in r.json()["detail"] and "limit of 3" in r.json()["detail"]
        assert int(r.headers["retry-after"]) > 0
        r = c.post("/api/batches", json={"sweep": {"seed": [1, 2]}})
        assert r.status_code == 429
        assert snapshot(c) == before
        assert c.post(f"/api/runs/{queued[0]}/cancel").status_code == 202
        ok = c.post("/api/runs", json=SHORT)
        assert ok.status_code == 202  # room again
        for rid in (first, *queued[1:], ok.json()["id"]):
            c.post(f"/api/runs/{rid}/cancel")
        assert wait_run(c, first)["status"] == "cancelled"


# ------------------------------------------------------------------------ CSV injection


@pytest.mark.parametrize(
    ("value", "safe"),
    [
        ("=1+2", "'=1+2"),
        ("+cmd", "'+cmd"),
        ("-2+3", "'-2+3"),
        ("@SUM(A1)", "'@SUM(A1)"),
        ("\t=x", "'\t=x"),
        ("  =x", "'  =x"),
        ("-0.5", "-0.5"),
        ("+1e3", "+1e3"),
        ("-inf", "-inf"),
        ("arc", "arc"),
        (-1.5, -1.5),
        (None, None),
    ],
)
def test_safe_cell(value: Any, safe: Any) -> None:
    assert safe_cell(value) == safe


def test_neutralise_csv_keeps_numbers_and_neutralises_text() -> None:
    text = '# from a,=1+2,b\ncommand_pct,dp_bar,q_lpm\n-0.5,+10,-3e-4\n"x,y",@here\n'
    assert neutralise_csv(text) == (
        "# from a,'=1+2,b\ncommand_pct,dp_bar,q_lpm\n-0.5,+10,-3e-4\n\"x,y\",'@here\n"
    )
    assert neutralise_csv(DEFAULT_CSV.decode()) == DEFAULT_CSV.decode()  # a map is unchanged


def _formula_cells(text: str) -> list[str]:
    cells = [c for row in csv.reader(io.StringIO(text)) for c in row]
    return [c for c in cells if safe_cell(c) != c]


@pytest.mark.slow
def test_generated_csvs_hold_no_formula(run_client: TestClient) -> None:
    planted = b'# =HYPERLINK("http://evil.example"),+1+1,-1+1,@SUM(1)\n' + DEFAULT_CSV
    fm = run_client.post(
        "/api/flowmaps", files={"file": ("m.csv", planted)}, data={"name": "a,=1+2,b"}
    ).json()
    base = {
        "controller": "drc",
        "payload_kg": 25.0,
        "flowmap_id": fm["id"],
        "valves": [{"gain_error": 0.1, "deadband_shift_pct": 2}] * 5,
    }
    ids = [
        run_client.post(
            "/api/runs",
            json={**base, "modes": m, "trajectory": {"v_max_rad_s": v, "q_end_rad": 0.65}},
        ).json()["id"]
        for m in ("auto", "standard")
        for v in (0.4, 1.0)
    ]
    for rid in ids:
        assert wait_run(run_client, rid)["status"] == "done"
    r = run_client.post("/api/calibrations", json={"run_ids": ids})
    assert r.status_code == 202, r.text
    url = f"/api/calibrations/{r.json()['id']}"
    cal = wait_status(run_client, url, 120)
    assert cal["status"] == "done", cal
    maps = [i for i in cal["flowmap_ids"] if i is not None]
    assert maps
    for fm_id in maps:
        text = run_client.get(f"/api/flowmaps/{fm_id}/csv").text
        assert "=1+2" in text and not _formula_cells(text), text[:400]
    amp = run_client.get(f"{url}/amplifier.csv").text
    assert not _formula_cells(amp)
    batch = run_client.post(
        "/api/batches", json={"base": {"duration_s": 0.05}, "sweep": {"flowmap_id": [fm["id"]]}}
    ).json()
    wait_batch(run_client, batch["id"])
    assert not _formula_cells(run_client.get(f"/api/batches/{batch['id']}/table.csv").text)
    series = run_client.get(f"/api/runs/{ids[0]}/series.csv", params={"every": 50}).text
    assert not _formula_cells(series)
    assert any(c.startswith("-") for c in series.splitlines()[-1].split(","))  # numbers stay


# ------------------------------------------------------------------------- token setting


@pytest.mark.parametrize("setting", [f"  {TOKEN}\n", f"\t{TOKEN} ", TOKEN])
def test_token_setting_is_stripped(tmp_path: Path, setting: str) -> None:
    assert Settings(api_token=SecretStr(setting)).token == TOKEN
    with app_client(tmp_path, api_token=setting) as c:
        auth = {"Authorization": f"Bearer {TOKEN}"}
        assert c.post("/api/runs", json={"duration_s": 0.01}, headers=auth).status_code == 202
        assert c.post("/api/runs", json={"duration_s": 0.01}).status_code == 401


@pytest.mark.parametrize("setting", ["two words", "tab\tinside", "ünïcode", "bell\x07"])
def test_unsendable_token_setting_is_refused_at_start(
    setting: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(pydantic.ValidationError, match="visible ASCII"):
        Settings(api_token=SecretStr(setting))
    monkeypatch.setenv("PROGVALVE_API_TOKEN", setting)
    with pytest.raises(pydantic.ValidationError, match="api_token"):
        Settings()


def test_blank_token_setting_means_no_token() -> None:
    assert Settings(api_token=SecretStr("   ")).token is None
