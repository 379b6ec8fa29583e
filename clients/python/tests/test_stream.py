"""The live stream, as a sync generator and as an async iterator, during a
real recoat."""

from __future__ import annotations

import asyncio
import threading

from conftest import SHORT, Daemon

from recoater_client import Recoater


def test_the_sync_stream_carries_status_and_the_passs_samples(client: Recoater) -> None:
    stream = client.stream(types=["status", "samples"], timeout=30)
    first = next(stream)
    assert first["type"] == "status" and "state" in first["status"]
    run = client.recoat(**SHORT)
    samples = 0
    states = set()
    for msg in stream:
        if msg["type"] == "samples":
            assert msg["run"] == run.id
            for s in msg["samples"]:
                assert {"t_s", "x_mm", "fx_n", "fz_n"} <= set(s)
            samples += len(msg["samples"]) + msg["lost_before"]
        else:
            states.add(msg["status"]["state"])
            if msg["status"]["state"] == "idle" and samples:
                break
    stream.close()
    rec = run.wait(timeout=30)
    assert "recoating" in states
    # Every decimated sample of the pass reached the stream (or was counted
    # as lost): the trace's rows.
    assert samples == rec["recording"]["trace_rows"], (samples, rec["recording"])


def test_the_async_stream_follows_a_recoat(daemon: Daemon, client: Recoater) -> None:
    async def watch() -> tuple[list[str], int]:
        seen: list[str] = []
        batches = 0
        started = threading.Event()
        run_id: list[int] = []

        async def drive() -> None:
            await asyncio.to_thread(started.wait)
            run_id.append((await asyncio.to_thread(client.recoat, **SHORT)).id)

        task = asyncio.create_task(drive())
        async for msg in client.astream(types=["status", "samples"]):
            if msg["type"] == "status":
                seen.append(msg["status"]["state"])
                started.set()
                if msg["status"]["state"] == "idle" and batches:
                    break
            else:
                assert not run_id or msg["run"] == run_id[0]
                batches += 1
        await task
        return seen, batches

    seen, batches = asyncio.run(asyncio.wait_for(watch(), timeout=60))
    assert "recoating" in seen and seen[-1] == "idle"
    assert batches > 0
