"""Binary measured logs (progvalve.logformats and read_measured_log): the format from the
bytes, channels found by name or mapped, rasters resampled onto the fastest, and refusals."""

from __future__ import annotations

import io
import tempfile
from pathlib import Path

import numpy as np
import pytest

from progvalve.errors import MeasuredLogError
from progvalve.logformats import Channel, detect_format
from progvalve.measured_log import guess_channel_map, inspect_log, read_measured_log
from tests.logfiles import FORMATS, channel_map, log_bytes, log_columns
from tests.progvalve.test_measured_log import _log, _text


@pytest.fixture(scope="module")
def columns() -> dict[str, np.ndarray]:
    return log_columns(_text(_log(mode=True)))


@pytest.mark.parametrize("fmt", FORMATS)
def test_the_format_comes_from_the_bytes_not_the_name(
    columns: dict[str, np.ndarray], fmt: str
) -> None:
    data = log_bytes(fmt, columns)
    assert detect_format(data[:2048]) == fmt
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "log.csv"  # a misleading name
        p.write_bytes(data)
        log = read_measured_log(p)
    assert log.format == fmt
    ref = read_measured_log(_text(_log(mode=True)))
    for k, v in ref.series.items():
        np.testing.assert_allclose(log.series[k], v, rtol=0, atol=1e-12, err_msg=k)


def test_text_is_csv() -> None:
    assert detect_format(b"t_s,q_rad\n0,0\n") == "csv"
    assert detect_format(b"MATLAB 5.0 MAT-file but only text") == "csv"


@pytest.mark.parametrize("fmt", FORMATS)
def test_a_channel_map_reads_the_loggers_own_names(
    columns: dict[str, np.ndarray], fmt: str
) -> None:
    data = log_bytes(fmt, columns, own_names=True)
    with pytest.raises(MeasuredLogError, match="missing required channel"):
        read_measured_log(data)
    chans = channel_map(columns, fmt)
    log = read_measured_log(data, channels=chans)
    assert log.channel_map == chans and log.sources["p1_pa"] == chans["p1_bar"]
    assert log.metadata()["format"] == fmt and log.metadata()["channel_map"] == chans


def test_a_csv_takes_a_channel_map_too() -> None:
    text = _text(_log()).replace("t_s", "Zeit", 1).replace("p1_bar", "P Kopf", 1)
    log = read_measured_log(text, channels={"t_s": "Zeit", "p1_bar": "P Kopf"})
    assert log.sources["t_s"] == "Zeit" and log.sources["p1_pa"] == "P Kopf"
    with pytest.raises(MeasuredLogError, match="does not have") as err:
        read_measured_log(text, channels={"t_s": "Time"})
    assert err.value.column == "Time"
    with pytest.raises(MeasuredLogError, match="both give the p1"):
        read_measured_log(text, channels={"p1_bar": "P Kopf", "p1_psi": "Zeit"})
    with pytest.raises(MeasuredLogError, match="not a quantity"):
        read_measured_log(text, channels={"temp_c": "Zeit"})


def _mdf_two_rasters(t_fast: np.ndarray, t_slow: np.ndarray) -> bytes:
    """An MDF 4 file: angle, p2, commands and mode at 500 Hz in one channel group, p1 and
    the supply pressure on a slower raster in another."""
    from asammdf import MDF, Signal

    q = np.deg2rad(10.0) * np.sin(t_fast)
    mdf = MDF(version="4.10")
    fast = [Signal(np.degrees(q), t_fast, name="q_deg"), Signal(30 + t_fast, t_fast, name="p2_bar")]
    fast += [Signal(np.full(t_fast.size, 10.0), t_fast, name=f"u{i}_pct") for i in range(1, 6)]
    mdf.append(fast)
    mdf.append(
        [
            Signal(50.0 + 2.0 * t_slow, t_slow, name="p1_bar"),
            Signal(np.full(t_slow.size, 69.0), t_slow, name="ps_bar"),
        ]
    )
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "two.mf4"
        mdf.save(str(p), overwrite=True)
        mdf.close()
        return p.read_bytes()


def test_channels_on_several_rasters_are_resampled_onto_the_fastest() -> None:
    t_fast = np.arange(0.0, 4.0, 0.002)
    t_slow = np.arange(0.0, 4.1, 0.01)
    log = read_measured_log(_mdf_two_rasters(t_fast, t_slow))
    np.testing.assert_allclose(log.series["t_s"], t_fast)  # the fastest raster, no time channel
    # linear in time: p1 = 50 + 2 t bar is exact on the fast raster
    np.testing.assert_allclose(log.series["p1_pa"], (50.0 + 2.0 * t_fast) * 1e5, rtol=1e-12)
    assert any("resampled linearly onto the fastest" in w for w in log.warnings)
    assert log.sample_rate_hz == pytest.approx(500.0)
    # the slow raster starts later: only the time both cover is kept
    late = read_measured_log(_mdf_two_rasters(t_fast, t_slow + 1.0))
    assert late.series["t_s"][0] == pytest.approx(1.0) and late.series["t_s"][-1] < 4.0
    assert any("the time every channel covers" in w for w in late.warnings)


def test_rasters_that_do_not_overlap_cannot_be_resampled() -> None:
    t_fast = np.arange(0.0, 4.0, 0.002)
    with pytest.raises(MeasuredLogError, match="do not overlap") as err:
        read_measured_log(_mdf_two_rasters(t_fast, np.arange(10.0, 14.0, 0.01)))
    assert err.value.column is not None


def test_a_text_channel_for_a_number_and_a_nan_are_refused(
    columns: dict[str, np.ndarray],
) -> None:
    bad = dict(columns)
    bad["p2_bar"] = np.array(["high"] * bad["p2_bar"].size)
    with pytest.raises(MeasuredLogError, match="holds text") as err:
        read_measured_log(log_bytes("parquet", bad))
    assert err.value.column == "p2_bar"
    bad = dict(columns)
    bad["u2_pct"] = bad["u2_pct"].copy()
    bad["u2_pct"][5] = np.nan
    with pytest.raises(MeasuredLogError, match="sample 5"):
        read_measured_log(log_bytes("hdf5", bad))
    bad = dict(columns)
    bad["mode"] = np.array(["SE"] * (bad["mode"].size - 1) + ["FLOAT"])
    with pytest.raises(MeasuredLogError, match="unknown mode 'FLOAT'"):
        read_measured_log(log_bytes("hdf5", bad))


def test_out_of_range_samples_are_named_by_sample(columns: dict[str, np.ndarray]) -> None:
    bad = dict(columns)
    bad["p1_bar"] = bad["p1_bar"].copy()
    bad["p1_bar"][12] = 900.0
    with pytest.raises(MeasuredLogError, match="at sample 12 is outside") as err:
        read_measured_log(log_bytes("mat5", bad))
    assert err.value.column == "p1_bar" and err.value.line is None


def test_a_large_binary_file_is_refused_by_its_size(columns: dict[str, np.ndarray]) -> None:
    data = log_bytes("parquet", columns)
    with pytest.raises(MeasuredLogError, match="more than the limit"):
        read_measured_log(io.BytesIO(data), max_bytes=len(data) - 1)


def test_guess_from_names_and_units() -> None:
    chans = [
        Channel("Zeit", 10, unit="s"),
        Channel("Boom Angle", 10, unit="°"),
        Channel("rig/P_head", 10, unit="psi"),
        Channel("rig/P_rod", 10, unit="bar"),
        Channel("Pump pressure", 10, unit="MPa"),
        Channel("Valve 3 current", 10, unit="mA"),
        Channel("cmd5", 10, unit="%"),
        Channel("rig/u1_pct", 10),
        Channel("mode", 10, text=True),
        Channel("oil temperature", 10, unit="°C"),
    ]
    g = guess_channel_map(chans)
    assert g == {
        "u1_pct": "rig/u1_pct",
        "mode": "mode",
        "t_s": "Zeit",
        "q_deg": "Boom Angle",
        "p1_psi": "rig/P_head",
        "p2_bar": "rig/P_rod",
        "ps_mpa": "Pump pressure",
        "u3_ma": "Valve 3 current",
        "u5_pct": "cmd5",
    }


def test_inspect_lists_a_csvs_columns() -> None:
    found = inspect_log(_text(_log(mode=True)))
    assert found.format == "csv"
    assert [c.name for c in found.channels][:3] == ["t_s", "q_rad", "p1_bar"]
    assert found.channels[0].n_samples == len(_log(mode=True)) - 1  # the rows less the header
    assert found.guess["p1_bar"] == "p1_bar"


def test_a_compressed_file_that_unpacks_past_the_limit_is_refused() -> None:
    """A small file of many samples (zeros compress well) may not unpack without bound."""
    import h5py
    import scipy.io

    buf = io.BytesIO()
    scipy.io.savemat(buf, {"rig": {"p1_bar": np.zeros(2_000_000)}}, do_compression=True)
    assert len(buf.getvalue()) < 100_000
    with pytest.raises(MeasuredLogError, match="unpacks to more than"):
        read_measured_log(buf.getvalue(), max_bytes=100_000)
    h5 = io.BytesIO()
    with h5py.File(h5, "w") as f:
        f.create_dataset("p1_bar", data=np.zeros(3_000_000), compression="gzip")
    assert len(h5.getvalue()) < 100_000
    with pytest.raises(MeasuredLogError, match="3000000 samples") as err:
        read_measured_log(h5.getvalue(), max_bytes=100_000)
    assert err.value.column == "p1_bar"


def test_a_damaged_file_is_refused_not_crashed(columns: dict[str, np.ndarray]) -> None:
    data = bytearray(log_bytes("parquet", columns))
    data[200:600] = bytes(400)  # the first column's pages overwritten
    with pytest.raises(MeasuredLogError, match="unreadable Apache Parquet file"):
        read_measured_log(bytes(data))
