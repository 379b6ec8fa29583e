"""Status, blade, homing, alarm, stop, the simulated weights, metrics and
the errors the daemon answers with (401, 403, 404, 409, 422), each as its
exception carrying the daemon's message, status and field."""

from __future__ import annotations

import pytest
from conftest import SHORT, Daemon

from recoater_client import (
    ApiError,
    BadRequest,
    Conflict,
    Forbidden,
    NotFound,
    Recoater,
    RunFailed,
    Unauthorized,
    ValidationError,
)


def test_status_home_blade_and_model(client: Recoater) -> None:
    st = client.status()
    assert st["state"] == "idle"
    assert {"phase", "current_run", "stepper", "piezo", "blade", "link", "last_error"} <= set(st)

    assert client.home() == {"homed": True}
    assert client.status()["stepper"]["homed"] is True

    model = client.blade_model()
    reach = model["max_level_um"]
    assert reach > 30, model
    assert len(model["left"]["up"]) > 10 and model["left"]["up"][0][0] == 0.0

    b = client.set_blade(12.0, tilt_um=1.0)
    assert b["commanded_height_um"] == 12.0
    assert b["commanded_tilt_um"] == 1.0
    # The positioner's open-loop prediction lands on the request within 1 µm.
    assert abs(0.5 * (b["predicted_left_um"] + b["predicted_right_um"]) - 12.0) < 1.0, b
    assert b["predicted_right_um"] - b["predicted_left_um"] == pytest.approx(1.0, abs=0.5)
    assert client.blade()["commanded_height_um"] == 12.0
    assert client.status()["piezo"]["left_v"] > 0.0

    # Stop raises the blade: 0 V on both piezos.
    s = client.stop()
    assert s["stopped"] is True
    st = client.status()
    assert st["piezo"] == {"left_v": 0.0, "right_v": 0.0}
    assert client.blade()["commanded_height_um"] is None


def test_a_value_out_of_range_is_a_422_naming_the_field_and_nothing_moves(client: Recoater) -> None:
    reach = client.blade()["max_level_um"]
    with pytest.raises(ValidationError) as e:
        client.set_blade(reach + 50.0)
    err = e.value
    assert err.status == 422
    assert err.field == "height_um"
    assert "outside the achievable range" in err.message
    assert err.method == "PUT" and err.path == "/api/v1/blade"
    assert client.status()["piezo"] == {"left_v": 0.0, "right_v": 0.0}

    with pytest.raises(ValidationError) as e:
        client.recoat(velocity_mm_s=1000.0, layer_um=50.0)
    assert e.value.field == "velocity_mm_s"
    assert client.status()["current_run"] is None
    # The run history holds no run for a refused recoat.
    assert all(r["params"]["velocity_mm_s"] != 1000.0 for r in client.iter_runs(kind="recoat"))


def test_unknown_objects_are_404(client: Recoater) -> None:
    for call in (
        lambda: client.run(999_999),
        lambda: client.recoat_record(999_999),
        lambda: client.trace_csv(999_999),
        lambda: client.trace_sidecar(999_999),
        lambda: client.get_print(999_999),
        lambda: client.sequence(999_999),
        lambda: client.discrepancy_file("no-such-report", "report.md"),
    ):
        with pytest.raises(NotFound) as e:
            call()
        assert e.value.status == 404 and e.value.message


def test_tokens_roles_and_their_errors(daemon: Daemon, viewer: Recoater) -> None:
    # No token, and a token the daemon does not know: 401.
    for token in (None, "not-a-token"):
        with Recoater(daemon.url, token=token) as anon:
            with pytest.raises(Unauthorized) as e:
                anon.status()
            assert e.value.status == 401
            with pytest.raises(Unauthorized):
                next(anon.stream(timeout=5))
    # A viewer reads and watches, and may stop, but not move anything: 403.
    assert viewer.status()["state"] in ("idle", "stopped")
    assert "recoater_bridge_samples_total" in viewer.metrics()
    with pytest.raises(Forbidden) as e:
        viewer.recoat(**SHORT)
    assert e.value.status == 403 and e.value.message
    with pytest.raises(Forbidden):
        viewer.set_blade(5.0)
    with pytest.raises(Forbidden):
        viewer.home()
    assert viewer.stop()["stopped"] is True
    msg = next(viewer.stream(types=["status"], timeout=10))
    assert msg["type"] == "status"


def test_a_busy_machine_is_a_409_and_stop_ends_the_run_safely(client: Recoater) -> None:
    # A slow pass over the whole bed, stopped once it is under way.
    run = client.recoat(velocity_mm_s=10.0, layer_um=50.0)
    with pytest.raises(Conflict) as e:
        client.recoat(**SHORT)
    assert e.value.status == 409
    assert f"run {run.id}" in e.value.message
    with pytest.raises(Conflict):
        client.home()
    import time

    deadline = time.monotonic() + 60
    while client.status()["phase"] != "pass":
        assert time.monotonic() < deadline, client.status()
        time.sleep(0.02)
    stopped = client.stop()
    assert stopped["aborted_run"] == run.id
    with pytest.raises(RunFailed) as f:
        run.wait(timeout=30)
    assert f.value.record["state"] == "aborted"
    st = client.status()
    assert st["piezo"] == {"left_v": 0.0, "right_v": 0.0}
    assert st["state"] in ("idle", "stopped")
    # The trace up to the stop is kept.
    df = run.trace()
    assert len(df) > 0
    assert run.wait(check=False)["state"] == "aborted"


def test_clear_alarm_and_the_simulated_weights(client: Recoater) -> None:
    assert client.clear_alarm() == {"cleared": True}
    placed = client.sim_load(50.0, "normal", 0.0)
    assert placed["fz_n"] == pytest.approx(-0.05 * 9.80665, rel=1e-6), placed
    with pytest.raises(ValidationError) as e:
        client.sim_load(6000.0, "normal", 0.0)
    assert e.value.field == "mass_g"
    assert client.sim_unload() is not None


def test_a_refused_body_keeps_the_daemons_message() -> None:
    e = ApiError(400, "boom", method="POST", path="/x")
    assert str(e) == "POST /x: 400: boom"
    from recoater_client.errors import error_for

    err = error_for(400, {"error": "expected value at line 1", "field": None}, method="POST", path="/api/v1/recoats")
    assert isinstance(err, BadRequest) and err.message == "expected value at line 1"
    plain = error_for(502, None, method="GET", path="/api/v1/status", text="Bad Gateway")
    assert type(plain) is ApiError and plain.message == "Bad Gateway"


def test_an_identification_sweep_is_a_run_with_its_report(tmp_path) -> None:
    from conftest import start_daemon, stop_daemon

    # A daemon of its own whose clock runs 400× faster: the sweep is about
    # 8.5 min of device time.
    d = start_daemon(tmp_path / "fast", time_scale=400.0)
    try:
        with d.client() as c:
            with pytest.raises(Conflict) as e:
                # Not homed: the sweep needs the axis at home.
                c.identify()
            assert "home" in e.value.message
            c.home()
            report = c.identify()
            assert report["rows"] > 100
            assert report["sweep_file"]
            runs = c.runs(kind="identification").runs
            assert len(runs) == 1 and runs[0]["state"] == "completed"
            assert runs[0]["result"]["rows"] == report["rows"]
    finally:
        stop_daemon(d)
