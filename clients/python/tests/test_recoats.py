"""Recoats: the run handle's wait and progress, the trace as a DataFrame
with its units and sidecar, the plot, and the run history with paging."""

from __future__ import annotations

import math

import matplotlib
import pandas as pd
import pytest
from conftest import SHORT

from recoater_client import Progress, Recoater, ValidationError, plot_trace

matplotlib.use("Agg")


def test_a_recoat_reports_progress_and_its_trace_is_a_dataframe_with_units(client: Recoater, tmp_path) -> None:
    seen: list[Progress] = []
    run = client.recoat(velocity_mm_s=20.0, layer_um=50.0, travel_mm=40.0)
    rec = run.wait(timeout=120, progress=seen.append, poll_s=0.01)
    assert rec["state"] == "completed", rec
    assert rec["id"] == run.id

    # Progress: the run's states in order, the phases of the cycle, and the
    # fraction of the travel never going back, ending at 1.
    assert seen[-1].state == "completed" and seen[-1].fraction == 1.0
    fractions = [p.fraction for p in seen]
    assert fractions == sorted(fractions), fractions
    assert "pass" in {p.phase for p in seen}, seen
    assert any(0.0 < p.fraction < 1.0 for p in seen), seen
    assert all(p.run_id == run.id for p in seen)

    df = run.trace()
    assert isinstance(df, pd.DataFrame)
    assert list(df.columns) == [
        "t_s",
        "x_mm",
        "fx_n",
        "fz_n",
        "normal_left_uv",
        "normal_right_uv",
        "shear_left_uv",
        "shear_right_uv",
        "position",
    ]
    assert all(dt.kind == "f" for dt in df.dtypes), df.dtypes
    assert len(df) == rec["summary"]["samples"] == rec["recording"]["trace_rows"]
    assert df.attrs["units"]["fx_n"] == "N"
    assert df.attrs["units"]["t_s"] == "s"
    assert df.attrs["units"]["shear_left_uv"] == "µV"
    # The sidecar is in the attributes: the same run, calibration and model
    # as the record, the sample rate and decimation of a 1 kS/s trace.
    assert df.attrs["run_id"] == run.id
    assert df.attrs["calibration_id"] == rec["calibration_id"]
    assert df.attrs["positioner_model_id"] == rec["positioner_model_id"]
    assert df.attrs["sample_rate_hz"] / df.attrs["decimation"] == pytest.approx(1000.0)
    assert df.attrs["sidecar"]["columns"] == list(df.columns)
    # The summary the daemon stored is the trace's own.
    assert df["fx_n"].mean() == pytest.approx(rec["summary"]["fx_mean_n"], rel=1e-3, abs=1e-6)
    assert df["fz_n"].max() == pytest.approx(rec["summary"]["fz_max_n"], rel=1e-3, abs=1e-6)
    # The carriage covers the travel, 40 mm at 20 mm/s: 2 s of device time.
    assert df["x_mm"].max() == pytest.approx(40.0, abs=0.5)
    assert df["t_s"].iloc[-1] == pytest.approx(2.0, abs=0.2)

    # The same trace through the runs route.
    same = client.trace(run.id)
    pd.testing.assert_frame_equal(df, same)
    assert same.attrs == df.attrs

    ax = plot_trace(df)
    assert len(ax.get_lines()) == 2
    assert ax.get_xlabel().endswith("(mm)") and "mN" in ax.get_ylabel()
    out = tmp_path / "trace.png"
    ax.figure.savefig(out)
    assert out.stat().st_size > 1000
    ax2 = run.plot_trace(against="t_s")
    assert ax2.get_xlabel().endswith("(s)")


def test_the_history_pages_with_cursors_and_filters(client: Recoater) -> None:
    ids = [client.recoat(**SHORT).wait(timeout=60)["id"] for _ in range(3)]
    page = client.runs(kind="recoat", limit=2)
    assert len(page.runs) == 2 and page.next_cursor is not None
    assert [r["id"] for r in page.runs] == sorted((r["id"] for r in page.runs), reverse=True)
    assert page.runs[0]["id"] == ids[-1]
    second = client.runs(kind="recoat", limit=2, cursor=page.next_cursor)
    assert second.runs[0]["id"] < page.runs[-1]["id"]

    walked = [r["id"] for r in client.iter_runs(kind="recoat", page_size=1)]
    assert walked == sorted(walked, reverse=True)
    assert set(ids) <= set(walked)
    assert walked == [r["id"] for r in client.runs(kind="recoat", limit=1000).runs]
    assert all(r["state"] == "completed" for r in client.iter_runs(kind="recoat", status="completed"))
    assert client.runs(kind="recoat", since="2999-01-01").runs == []

    frame = client.runs_frame()
    assert {"id", "state", "velocity_mm_s", "fx_mean_n", "fz_max_n"} <= set(frame.columns)
    assert set(ids) <= set(frame["id"])

    with pytest.raises(ValidationError) as e:
        client.runs(limit=0)
    assert e.value.field == "limit"
    with pytest.raises(ValidationError) as e:
        client.runs(since="yesterday-ish")
    assert e.value.field == "since"


def test_a_queued_recoat_runs_after_the_one_before(client: Recoater) -> None:
    first = client.recoat(**SHORT)
    second = client.recoat(**SHORT, queue=True)
    a, b = first.wait(timeout=60), second.wait(timeout=60)
    assert a["state"] == b["state"] == "completed"
    assert b["started_at"] >= a["finished_at"]
    assert not math.isnan(b["summary"]["fx_mean_n"])


def test_a_text_that_is_not_a_trace_is_refused_by_name() -> None:
    from recoater_client import to_dataframe

    with pytest.raises(ValueError, match="empty"):
        to_dataframe("")
    with pytest.raises(ValueError, match="no t_s column"):
        to_dataframe("a,b\n1,2\n")
    df = to_dataframe("t_s,x_mm,fx_n,position\n0.001,0.0,0.002,\n0.002,0.1,0.003,0.5\n")
    assert df["position"].isna().tolist() == [True, False]
    assert df.attrs["units"] == {"t_s": "s", "x_mm": "mm", "fx_n": "N", "position": "1"}
