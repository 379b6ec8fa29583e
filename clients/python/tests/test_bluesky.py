"""The ophyd device in a Bluesky RunEngine: a scan of blade heights whose
events carry each recoat's force summary, and a recoat flown with its trace
as the data."""

from __future__ import annotations

import bluesky.plan_stubs as bps
import bluesky.plans as bp
import pytest
from bluesky import RunEngine
from bluesky.utils import FailedStatus

from recoater_client import Conflict, Recoater
from recoater_client.bluesky import SUMMARY_FIELDS, RecoatFlyer, RecoaterDevice


def collect_docs(RE: RunEngine, plan) -> list[tuple[str, dict]]:
    docs: list[tuple[str, dict]] = []
    RE(plan, lambda name, doc: docs.append((name, doc)))
    return docs


def test_a_plan_scans_three_blade_heights_and_records_the_force_summaries(client: Recoater) -> None:
    RE = RunEngine({})
    dev = RecoaterDevice(client, name="recoater")
    dev.velocity.put(100.0)
    dev.travel_mm.put(20.0)
    dev.layer_um.put(50.0)
    heights = [5.0, 15.0, 25.0]

    docs = collect_docs(RE, bp.list_scan([dev], dev.blade, heights))
    names = [n for n, _ in docs]
    assert names[0] == "start" and names[-1] == "stop"
    assert docs[-1][1]["exit_status"] == "success", docs[-1][1]
    events = [d for n, d in docs if n == "event"]
    assert len(events) == 3

    descriptor = next(d for n, d in docs if n == "descriptor")
    keys = descriptor["data_keys"]
    assert keys["recoater_blade"]["units"] == "um"
    assert keys["recoater_velocity"]["units"] == "mm/s"
    for k in SUMMARY_FIELDS:
        assert f"recoater_{k}" in keys
    assert descriptor["configuration"]["recoater"]["data"]["recoater_layer_um"] == 50.0

    run_ids = []
    for h, ev in zip(heights, events):
        data = ev["data"]
        # The blade went to the height asked for (within the positioner's
        # 1 µm), and the recoat ran at it.
        assert data["recoater_blade"] == pytest.approx(h, abs=1.0)
        rec = client.run(data["recoater_run_id"])
        assert rec["state"] == "completed"
        assert rec["params"]["blade_height_um"] == pytest.approx(data["recoater_blade"])
        assert rec["params"]["velocity_mm_s"] == 100.0
        # The event carries the run's own force summary.
        for k in SUMMARY_FIELDS:
            assert data[f"recoater_{k}"] == pytest.approx(rec["summary"][k])
        assert data["recoater_samples"] == rec["summary"]["samples"] > 0
        run_ids.append(data["recoater_run_id"])
    assert len(set(run_ids)) == 3
    # A plan that only moves the blade leaves it there: at the normal end of
    # a plan nothing is stopped (each recoat raises the blade itself).
    RE(bps.mv(dev.blade, 12.0))
    assert client.blade()["commanded_height_um"] == pytest.approx(12.0)
    assert dev.blade.position == pytest.approx(12.0, abs=1.0)


def test_a_grid_of_height_and_velocity(client: Recoater) -> None:
    RE = RunEngine({})
    dev = RecoaterDevice(client, name="r")
    dev.travel_mm.put(20.0)
    docs = collect_docs(RE, bp.grid_scan([dev], dev.blade, 10.0, 20.0, 2, dev.velocity, 50.0, 100.0, 2))
    events = [d["data"] for n, d in docs if n == "event"]
    assert len(events) == 4
    pairs = {(round(e["r_blade"]), e["r_velocity"]) for e in events}
    assert pairs == {(10, 50.0), (10, 100.0), (20, 50.0), (20, 100.0)}
    for e in events:
        assert client.run(e["r_run_id"])["params"]["velocity_mm_s"] == e["r_velocity"]


def test_a_refused_move_fails_the_plan_with_the_daemons_message(client: Recoater) -> None:
    RE = RunEngine({})
    dev = RecoaterDevice(client, name="recoater")
    # A recoat the daemon refuses (a print holds the machine) fails the
    # plan with the 409's message.
    p = client.start_print(layers=2, velocity_mm_s=100.0, layer_um=50.0, travel_mm=20.0, monitor={"enabled": False})
    p.wait_for("waiting", timeout=60)
    with pytest.raises(FailedStatus) as e:
        RE(bp.count([dev]))
    cause = e.value.__cause__
    assert isinstance(cause, Conflict), repr(cause)
    assert f"print {p.id}" in cause.message
    # The refused recoat changed nothing: the print still waits.
    assert client.get_print(p.id)["state"] == "waiting"
    # Bluesky's stop of the device (as on an aborted plan that moved it) is
    # the daemon's stop: the safe state, and the print ends.
    dev.stop()
    assert client.get_print(p.id)["state"] == "cancelled"
    assert client.status()["piezo"] == {"left_v": 0.0, "right_v": 0.0}

    # Values out of range are refused before anything is sent.
    dev.blade.refresh()
    with pytest.raises(ValueError):
        # Outside the model's reach: refused by the positioner before the daemon.
        RE(bps.mv(dev.blade, dev.blade.limits[1] + 10.0))
    with pytest.raises(ValueError):
        RE(bps.mv(dev.velocity, 1000.0))


def test_a_recoat_flown_records_its_trace(client: Recoater) -> None:
    RE = RunEngine({})
    flyer = RecoatFlyer(client, velocity_mm_s=100.0, layer_um=50.0, travel_mm=20.0, name="recoat")
    docs = collect_docs(RE, bp.fly([flyer]))
    assert docs[-1][1]["exit_status"] == "success", docs[-1][1]
    descriptor = next(d for n, d in docs if n == "descriptor")
    assert descriptor["name"] == "trace"
    assert descriptor["data_keys"]["recoat_fx_n"]["units"] == "N"
    rows = []
    for n, d in docs:
        if n == "event":
            rows.append(d["data"])
        elif n == "event_page":
            rows.extend(dict(zip(d["data"], vals)) for vals in zip(*d["data"].values()))
    rec = client.run(flyer.run.id)
    assert rec["state"] == "completed"
    assert len(rows) == rec["recording"]["trace_rows"] > 0
    df = flyer.run.trace()
    assert [r["recoat_fx_n"] for r in rows] == pytest.approx(list(df["fx_n"]))
