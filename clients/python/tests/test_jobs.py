"""Prints, sequences, the calibration session and the discrepancy workflow,
driven through the client on the real daemon."""

from __future__ import annotations

import pytest
from conftest import SHORT, WEIGHT_SEQUENCE

from recoater_client import CalibrationSession, Conflict, NotFound, Recoater, ValidationError


#: The layer monitor off: a 20 mm pass never reaches the build area, which
#: the monitor would call a short feed and pause on.
NO_MONITOR = {"enabled": False}


def test_a_print_waits_pauses_resumes_continues_and_cancels(client: Recoater) -> None:
    p = client.start_print(layers=3, **SHORT, monitor=NO_MONITOR)
    assert p.snapshot["layers"] == 3
    p.wait_for("waiting", timeout=60)
    assert p.state == "waiting"
    # The print holds the machine: a direct recoat is refused.
    with pytest.raises(Conflict) as e:
        client.recoat(**SHORT)
    assert f"print {p.id}" in e.value.message

    layers = p.layers()
    assert len(layers) == 1 and layers[0]["layer"] == 0
    assert layers[0]["state"] == "completed"
    assert "verdict" in layers[0]

    assert p.pause()["state"] == "paused"
    with pytest.raises(Conflict):
        p.pause()
    with pytest.raises(Conflict) as e:
        p.continue_()
    assert "paused" in e.value.message
    assert p.resume()["state"] == "waiting"
    p.continue_()
    p.wait_for("waiting", timeout=60)
    assert p.refresh()["next_layer"] == 2
    page = client.print_layers(p.id, from_=1, limit=1)
    assert [row["layer"] for row in page["layers"]] == [1] and page["next_from"] is None
    assert p.id in [q["id"] for q in client.prints()]

    assert p.cancel()["state"] == "cancelled"
    with pytest.raises(Conflict):
        p.cancel()
    with pytest.raises(ValidationError) as e:
        client.start_print(layers=0, **SHORT)
    assert e.value.field == "layers"


def test_a_print_driven_to_its_end(client: Recoater) -> None:
    p = client.start_print(layers=2, **SHORT, monitor=NO_MONITOR)
    exposed = []
    final = p.run_layers(timeout=120, on_layer=lambda snap: exposed.append(snap["next_layer"]))
    assert final["state"] == "completed", final
    # It waits after every layer but the last.
    assert exposed == [1]
    assert [layer["state"] for layer in p.layers()] == ["completed", "completed"]
    assert client.get_print(p.id)["state"] == "completed"


def test_the_layer_monitor_pauses_a_short_feed_and_says_why(client: Recoater) -> None:
    p = client.start_print(layers=2, **SHORT)
    snap = p.wait_for("paused", timeout=60)
    assert snap["state"] == "paused"
    assert "short feed" in snap["message"]
    assert snap["alerts"][0]["verdict"] == "short_feed"
    assert p.layers()[0]["verdict"] == "short_feed"
    p.cancel()


SEQUENCE = """
name = "pytest"
[[step]]
do = "home"
[[step]]
do = "prompt"
message = "Level the bed, then confirm."
[[step]]
do = "recoat"
velocity_mm_s = 100.0
layer_um = 50.0
travel_mm = 20.0
"""


def test_sequences_by_name_and_by_text_with_prompts(client: Recoater) -> None:
    names = [f["name"] for f in client.sequence_files()]
    assert "velocity-study" in names and "force-calibration" in names

    job = client.start_sequence(sequence=SEQUENCE)
    prompts, progress = [], []

    def answer(p: dict) -> bool:
        prompts.append(p["prompt"])
        return True

    final = job.follow(on_prompt=answer, on_progress=progress.append, timeout=120)
    assert final["state"] == "completed", final
    assert prompts == ["Level the bed, then confirm."]
    assert [s["outcome"] for s in final["log"]] == ["ok", "ok", "ok"]
    assert progress[-1] == final and len(progress) >= 3
    recoat_run = final["log"][2]["run"]
    assert client.run(recoat_run)["sequence_id"] == job.id

    # Without an answer, following stops at the prompt; nothing is confirmed
    # on the operator's behalf.
    job = client.start_sequence(name="velocity-study")
    at = job.follow(timeout=60)
    assert at["state"] == "waiting_for_operator"
    assert "Fill the powder reservoir" in at["prompt"]
    assert client.sequence(job.id)["state"] == "waiting_for_operator"
    assert job.cancel()["state"] == "aborted"
    with pytest.raises(Conflict):
        job.confirm()

    with pytest.raises(NotFound):
        client.start_sequence(name="no-such-sequence")
    with pytest.raises(ValidationError) as e:
        client.start_sequence(name="../etc/passwd")
    assert e.value.field == "name"
    with pytest.raises(ValidationError) as e:
        client.start_sequence(sequence='name = "bad"\n[[step]]\ndo = "recoat"\nvelocity_mm_s = 1000.0\nlayer_um = 50.0\n')
    assert "velocity_mm_s" in e.value.message
    with pytest.raises(ValueError):
        client.start_sequence()


def calibration_run(client: Recoater) -> int:
    s = client.start_calibration(sequence=WEIGHT_SEQUENCE)
    assert s.state == "waiting_for_operator" and s.prompt
    final = s.run(CalibrationSession.simulated_weights(client))
    assert final["state"] == "completed", final
    return final["run_id"]


def test_a_calibration_session_and_the_discrepancy_workflow_on_its_runs(client: Recoater) -> None:
    s = client.start_calibration(sequence=WEIGHT_SEQUENCE)
    assert s.snapshot["steps"] == 18
    with pytest.raises(Conflict):
        client.start_calibration(sequence=WEIGHT_SEQUENCE)
    assert s.current is not None and s.current["mass_g"] == 0.0
    place = CalibrationSession.simulated_weights(client)
    place(s.current)
    s.confirm()
    assert s.snapshot["step"] == 1 and len(s.snapshot["readings"]) == 1
    assert s.refresh()["readings"] == s.snapshot["readings"]
    assert s.cancel()["state"] == "cancelled"
    assert client.calibration()["state"] == "cancelled"
    with pytest.raises(Conflict):
        client.confirm_calibration()

    ids = [calibration_run(client) for _ in range(3)]
    session = client.calibration()
    assert session["state"] == "completed"
    assert session["result"]["calibration_id"]
    assert client.run(ids[-1])["kind"] == "calibration"

    seen: list[dict] = []
    report = client.discrepancy(runs=ids, seed=1, progress=seen.append)
    assert report["kind"] == "force"
    # The live stream's messages of this run: running, then done with the
    # report's id and verdict.
    assert seen and seen[0]["state"] == "running", seen
    assert seen[-1]["state"] == "done" and seen[-1]["id"] == report["id"], seen
    assert seen[-1]["verdict"] == report["verdict"]
    assert report["verdict"] in ("accepted", "ambiguous", "none", "unexplained")
    md = client.discrepancy_file(report["id"], "report.md")
    assert md.startswith("#") and "force" in md.lower()
    again = client.discrepancy_file(report["id"], "report.json")
    assert '"verdict"' in again
    with pytest.raises(NotFound):
        client.discrepancy_file(report["id"], "../recoater.db")
    with pytest.raises(NotFound) as e:
        client.discrepancy(runs=[999_999])
    assert "999999" in e.value.message
    with pytest.raises(ValueError):
        client.discrepancy()
