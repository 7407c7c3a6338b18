"""The command line through a real ``progvalve serve`` (``--url`` and ``PROGVALVE_URL``): the
same files as the commands write here, for the same inputs; and the service's practice logs
(``POST /api/measurements/practice``), a stored log's file and the excitation plan in chosen
units, against the library."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from progvalve.cli import main
from progvalve.errors import MeasuredLogError
from progvalve.excitation import excitation_plan, practice_log, random_valves
from progvalve.measured_log import read_measured_log
from tests.server.serverproc import running_server, server_env
from tests.server.test_calibrations import wait_job

pytestmark = pytest.mark.slow  # 40 s simulated logs, calibrations and a real server

UNITS = ["--angle-unit", "deg", "--pressure-unit", "psi", "--command-unit", "ma"]
PSI_DEG_MA = {"time": "s", "angle": "deg", "pressure": "psi", "command": "ma"}


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    data_dir = tmp_path_factory.mktemp("cli-remote")
    env = server_env(PROGVALVE_WORKERS="1", PROGVALVE_PRESTART_WORKERS="true")
    with running_server(data_dir, data_dir.parent / f"{data_dir.name}.log", env=env) as srv:
        yield srv.url


@pytest.fixture(scope="module")
def api(url: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=url, timeout=600.0) as c:
        yield c


def cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(["--quiet" if a == "-q" else a for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


# -- the service's practice logs ----------------------------------------------------------------


def test_a_practice_log_is_the_library_s_and_keeps_its_true_valves(api: httpx.Client) -> None:
    body = {
        "valve_seed": 4,
        "seed": 3,
        "payload_kg": 10,
        "units": PSI_DEG_MA,
        "max_current_ma": 800,
        "mode": True,
        "delimiter": "semicolon",
        "duration_s": 20,
    }
    r = api.post("/api/measurements/practice", json=body)
    assert r.status_code == 201, r.text
    rec = r.json()
    lib = practice_log(
        duration_s=20.0,
        valve_seed=4,
        seed=3,
        payload_kg=10.0,
        units=PSI_DEG_MA,
        max_current_ma=800.0,
        mode=True,
        delimiter=";",
    )
    assert rec["practice"] == json.loads(json.dumps(lib.truth()))
    assert rec["practice"]["valves"] == [
        {"gain_error": v.gain_error, "deadband_shift_pct": v.deadband_shift_pct}
        for v in random_valves(4)
    ]
    assert rec["has_mode"] and rec["max_current_ma"] == 800.0 and rec["n_rows"] == 10001
    f = api.get(f"/api/measurements/{rec['id']}/file")
    assert f.status_code == 200 and f.text == lib.text
    assert f.headers["content-disposition"].endswith(f'{rec["id"]}.csv"')
    series = api.get(f"/api/measurements/{rec['id']}/series").json()["columns"]
    for name, values in lib.log.series.items():
        assert series[name] == values.tolist(), name
    # the same options make the same file: 409 naming it, unless asked for a second copy
    again = api.post("/api/measurements/practice", json=body)
    assert again.status_code == 409 and again.json()["existing"]["id"] == rec["id"]
    second = api.post("/api/measurements/practice", json={**body, "allow_duplicate": True})
    assert second.status_code == 201 and second.json()["id"] != rec["id"]
    api.delete(f"/api/measurements/{second.json()['id']}")
    # a calibration of practice logs knows their true valves
    cal = api.post("/api/calibrations", json={"measurement_ids": [rec["id"]]}).json()
    job = wait_job(api, f"/api/calibrations/{cal['id']}", timeout_s=600.0)
    assert job["status"] == "done" and job["true_valves"] == rec["practice"]["valves"]
    api.delete(f"/api/measurements/{rec['id']}")


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"rate_hz": 300}, "rate_hz"),
        ({"rate_hz": 5000}, "rate_hz"),
        ({"duration_s": 100}, "duration_s"),
        ({"payload_kg": 400}, "payload_kg"),
        ({"valves": [{"gain_error": 0.1}] * 4}, "valves"),
        ({"valves": [{"gain_error": 5.0}] * 5}, "gain_error"),
        ({"units": {"command": "ma"}}, "max_current_ma"),
        ({"units": {"pressure": "kpa"}}, "pressure"),
        ({"flowmap_id": "fm-nope"}, "flowmap_id"),
        ({"seed": -1}, "seed"),
    ],
)
def test_a_refused_practice_names_the_field_and_stores_nothing(
    api: httpx.Client, change: dict[str, Any], field: str
) -> None:
    before = api.get("/api/measurements").json()
    r = api.post("/api/measurements/practice", json={"duration_s": 5, **change})
    assert r.status_code == 422, r.text
    locs = [".".join(map(str, d["loc"])) for d in r.json()["detail"]]
    assert any(field in loc for loc in locs), locs
    assert api.get("/api/measurements").json() == before


def test_a_stored_log_s_file_is_the_uploaded_bytes(api: httpx.Client) -> None:
    text = practice_log(duration_s=5.0).text.replace("# practice", "# uploaded", 1).encode()
    up = api.post("/api/measurements", files={"file": ("mon.csv", text, "text/csv")})
    assert up.status_code == 201, up.text
    mid = up.json()["id"]
    assert api.get(f"/api/measurements/{mid}/file").content == text
    assert up.json()["practice"] is None
    assert api.get("/api/measurements/ms-nope/file").status_code == 404
    api.delete(f"/api/measurements/{mid}")
    assert api.get(f"/api/measurements/{mid}/file").status_code == 404


def test_the_excitation_plan_in_chosen_units(api: httpx.Client) -> None:
    r = api.get(
        "/api/excitation.csv",
        params={"duration_s": 12, "rate_hz": 250, "time_unit": "ms", "angle_unit": "deg"},
    )
    assert r.status_code == 200
    assert r.text == excitation_plan(12.0, dt_s=1.0 / 250).to_csv(time="ms", angle="deg")
    assert api.get("/api/excitation.csv").text == excitation_plan(40.0).to_csv()
    for params in ({"angle_unit": "furlong"}, {"rate_hz": 0}, {"rate_hz": 2000}):
        bad = api.get("/api/excitation.csv", params=params)
        assert bad.status_code == 422
        assert next(iter(params)) in json.dumps(bad.json()["detail"])


# -- every command here and through the service -------------------------------------------------


@pytest.fixture(scope="module")
def both(url: str, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The same practice logs made here and through the service."""
    here, there = tmp_path_factory.mktemp("here"), tmp_path_factory.mktemp("there")
    for d, remote in ((here, []), (there, ["--url", url])):
        for seed, name in ((1, "rig.csv"), (6, "fresh.csv")):
            code = main(
                [
                    "practice",
                    "--quiet",
                    *UNITS,
                    "--max-current-ma",
                    "800",
                    "--valve-seed",
                    "3",
                    "--seed",
                    str(seed),
                    "--out",
                    str(d / name),
                    *remote,
                ]
            )
            assert code == 0
    return {"here": here, "there": there}


def test_practice_writes_the_same_log_through_the_service(
    both: dict[str, Path], url: str, api: httpx.Client, tmp_path: Path
) -> None:
    for name in ("rig.csv", "fresh.csv"):
        assert (both["here"] / name).read_bytes() == (both["there"] / name).read_bytes()
    here = json.loads((both["here"] / "rig.truth.json").read_text())
    there = json.loads((both["there"] / "rig.truth.json").read_text())
    mid = there.pop("measurement_id")
    assert mid.startswith("ms-") and here.pop("measurement_id") is None
    assert here == there
    # the same practice again: the service's stored log, not a second copy
    stored = len(api.get("/api/measurements").json())
    code = main(
        [
            "practice",
            "--quiet",
            *UNITS,
            "--max-current-ma",
            "800",
            "--valve-seed",
            "3",
            "--out",
            str(tmp_path / "again.csv"),
            "--url",
            url,
        ]
    )
    assert code == 0
    assert (tmp_path / "again.csv").read_bytes() == (both["there"] / "rig.csv").read_bytes()
    assert json.loads((tmp_path / "again.truth.json").read_text())["measurement_id"] == mid
    assert len(api.get("/api/measurements").json()) == stored


@pytest.fixture(scope="module")
def calibrations(both: dict[str, Path], url: str) -> dict[str, Path]:
    out = {}
    for side, remote in (("here", []), ("there", ["--url", url])):
        d = both[side]
        code = main(
            [
                "calibrate",
                "--quiet",
                str(d / "rig.csv"),
                "--max-current-ma",
                "800",
                "--out",
                str(d / "cal"),
                *remote,
            ]
        )
        assert code == 0
        out[side] = d / "cal"
    return out


def _without_provenance(doc: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in doc.items() if k != "provenance"}
    out["valves"] = [{k: v for k, v in x.items() if k != "map_name"} for x in doc["valves"]]
    return out


REL = 1e-6
"""Numbers of a fit agree to this: its least squares run on the process's BLAS, whose last
digits depend on how many threads it has (the service's worker or this process), and the
standard deviations, from an inverted normal matrix, carry that noise amplified to ~1e-9."""
NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def close(a: Any, b: Any) -> bool:
    """The same structure, and the same numbers within :data:`REL`."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(close(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(close(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float | int) and isinstance(b, float | int) and not isinstance(a, bool):
        return math.isclose(a, b, rel_tol=REL, abs_tol=1e-300)
    return bool(a == b)


def close_text(a: str, b: str) -> bool:
    """Texts that differ only in the last digits of their numbers."""
    return NUMBER.sub("#", a) == NUMBER.sub("#", b) and close(
        [float(x) for x in NUMBER.findall(a)], [float(x) for x in NUMBER.findall(b)]
    )


def test_calibrate_writes_the_same_files_through_the_service(
    calibrations: dict[str, Path], api: httpx.Client, both: dict[str, Path]
) -> None:
    here, there = calibrations["here"], calibrations["there"]
    assert (here / "catalogue.csv").read_bytes() == (there / "catalogue.csv").read_bytes()
    for name in ("amplifier.csv", "plant.json"):
        assert close_text((here / name).read_text(), (there / name).read_text()), name
    a = json.loads((here / "calibration.json").read_text())
    b = json.loads((there / "calibration.json").read_text())
    assert a["calibration_id"] is None and b["calibration_id"].startswith("cal-")
    for key in ("valves", "n_samples", "rms_residual_lpm", "amplifier_settings", "plant", "maps"):
        assert close(a[key], b[key]), key
    for x, y in zip(a["log_coverage"], b["log_coverage"], strict=True):
        assert {k: y[k] for k in x} == x  # the service's adds the measurement id
    for i in range(1, 6):  # the maps, less their provenance line
        ma = (here / f"valve{i}_calibrated.csv").read_text().split("\n", 1)
        mb = (there / f"valve{i}_calibrated.csv").read_text().split("\n", 1)
        assert close_text(ma[1], mb[1])
        assert b["calibration_id"] in mb[0] and "from log rig.csv" in ma[0]
    da = json.loads((here / "controller.json").read_text())
    db = json.loads((there / "controller.json").read_text())
    assert close(_without_provenance(da), _without_provenance(db))
    assert db == api.get(f"/api/calibrations/{b['calibration_id']}/controller.json").json()
    ha = [ln for ln in (here / "controller.h").read_text().splitlines() if not ln.startswith(" *")]
    hb = [ln for ln in (there / "controller.h").read_text().splitlines() if not ln.startswith(" *")]
    assert close_text("\n".join(ha), "\n".join(hb))  # only the provenance comment differs
    ra, rb = ((d / "report.txt").read_text().splitlines()[2:] for d in (here, there))
    assert [NUMBER.sub("#", x) for x in ra] == [NUMBER.sub("#", x) for x in rb]  # rounded figures
    # the service's record knows the practice log's true valves
    rec = api.get(f"/api/calibrations/{b['calibration_id']}").json()
    truth = json.loads((both["there"] / "rig.truth.json").read_text())["valves"]
    assert rec["true_valves"] == truth


def test_validate_export_through_the_service(
    calibrations: dict[str, Path],
    both: dict[str, Path],
    url: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    fresh = str(both["here"] / "fresh.csv")
    res = {}
    for side, remote in (("here", []), ("there", ["--url", url])):
        out = both[side] / "val"
        code, stdout, err = cli(
            capsys,
            "validate",
            "-q",
            fresh,
            "--max-current-ma",
            "800",
            "--calibration",
            str(calibrations["there"]),
            "--out",
            str(out),
            *remote,
        )
        assert code == 0, err
        res[side] = json.loads(stdout)
    a, b = res["here"], res["there"]
    assert b.pop("measurement_id").startswith("ms-") and a.pop("measurement_id") is None
    assert b.pop("calibration_id").startswith("cal-") and a.pop("calibration_id") is None
    # the same numbers within REL: one side may still run the uncompiled engine while the
    # compiled one builds, whose sums end in other last digits
    assert close(a, b) and a["fit_p1_pct"] >= 70.0
    # (the chambers rest shut in the dwells, where an open-loop replay keeps its offset)
    here_csv = (both["here"] / "val" / "validation.csv").read_bytes()
    assert here_csv == (both["there"] / "val" / "validation.csv").read_bytes()
    # a directory calibrated here cannot be validated through the service
    code, _, err = cli(
        capsys, "validate", "-q", fresh, "--calibration", str(calibrations["here"]), "--url", url
    )
    assert code == 2 and "calibrated on this computer" in err
    # the stored set of the service's calibration, exported
    code, _, _ = cli(
        capsys,
        "export",
        "-q",
        "--calibration",
        str(calibrations["there"]),
        "--out",
        str(both["there"] / "deploy"),
        "--url",
        url,
    )
    assert code == 0
    for name in ("controller.json", "controller.h"):
        got = (both["there"] / "deploy" / name).read_bytes()
        assert got.rstrip() == (calibrations["there"] / name).read_bytes().rstrip(), name


def test_tune_run_excitation_flowmap_through_the_service(
    tmp_path: Path, url: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from tests.conftest import REPO

    scenario = tmp_path / "scenario.json"
    scenario.write_text(json.dumps({"payload_kg": 10, "duration_s": 2.5}))
    outs = {}
    for side, remote in (("here", []), ("there", ["--url", url])):
        d = tmp_path / side
        assert (
            cli(
                capsys,
                "tune",
                "-q",
                str(scenario),
                "--max-evals",
                "3",
                "--out",
                str(d / "tuned"),
                *remote,
            )[0]
            == 0
        )
        assert (
            cli(
                capsys,
                "excitation",
                "-q",
                "--angle-unit",
                "mm",
                "--rate-hz",
                "20",
                "--out",
                str(d / "plan.csv"),
                *remote,
            )[0]
            == 0
        )
        run = tmp_path / "run.json"
        run.write_text(json.dumps({"controller": "drc", "duration_s": 1.0}))
        code, stdout, _ = cli(
            capsys, "run", "-q", str(run), "--series", str(d / "run.csv"), *remote
        )
        assert code == 0
        fm_code, fm_out, _ = cli(
            capsys, "flowmap", "-q", str(REPO / "data/flowmaps/generic-poppet-30lpm.csv"), *remote
        )
        assert fm_code == 0
        outs[side] = (d, json.loads(stdout), json.loads(fm_out))
    (a, run_a, fm_a), (b, run_b, fm_b) = outs["here"], outs["there"]
    assert (a / "tuned" / "gains.json").read_bytes() == (b / "tuned" / "gains.json").read_bytes()
    ta = json.loads((a / "tuned" / "tuning.json").read_text())
    tb = json.loads((b / "tuned" / "tuning.json").read_text())
    assert tb.pop("tuning_id").startswith("tune-") and ta.pop("tuning_id") is None
    assert ta == tb
    da = json.loads((a / "tuned" / "controller.json").read_text())
    db = json.loads((b / "tuned" / "controller.json").read_text())
    assert _without_provenance(da) == _without_provenance(db)
    assert (a / "plan.csv").read_bytes() == (b / "plan.csv").read_bytes()
    assert run_a == run_b and run_a["status"] == "done"
    assert (a / "run.csv").read_bytes() == (b / "run.csv").read_bytes()
    assert fm_a == fm_b


def test_the_service_s_refusal_of_a_bad_log_names_the_file_line_and_column(
    url: str, tmp_path: Path, api: httpx.Client
) -> None:
    text = practice_log(duration_s=5.0, seed=9).text.splitlines()
    head = next(i for i, ln in enumerate(text) if not ln.startswith("#"))
    cells = text[head + 4].split(",")
    cells[3] = "NaN"  # p2 of the fourth sample
    text[head + 4] = ",".join(cells)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(text) + "\n")
    col = text[head].split(",")[3]
    before = api.get("/api/measurements").json()
    env = {**os.environ, "PROGVALVE_URL": url}  # the variable instead of --url
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "progvalve.cli",
            "calibrate",
            str(bad),
            "--out",
            str(tmp_path / "c"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 2
    assert f"error: {bad}: line {head + 5}, column '{col}'" in proc.stderr, proc.stderr
    assert api.get("/api/measurements").json() == before
    with pytest.raises(MeasuredLogError, match=f"line {head + 5}, column '{col}'"):
        read_measured_log(bad)  # the same refusal as here
