"""The client of the recoater daemon's REST API and live stream.

Every method that sends a request is marked with the operation it covers
(``METHOD /path`` of the daemon's OpenAPI document, ``/api/v1/openapi.json``);
:meth:`Recoater.operations` lists them, and the test suite checks the list
against the document a real daemon serves, so an endpoint without client
support fails it.
"""

from __future__ import annotations

import json
import time
from collections.abc import AsyncIterator, Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar
from urllib.parse import quote, urlsplit, urlunsplit

import httpx
import pandas as pd

from . import trace as _trace
from .errors import Conflict, RunFailed, WaitTimeout, error_for

F = TypeVar("F", bound=Callable[..., Any])

#: Run states in which a run has not ended yet.
ACTIVE_RUN_STATES = frozenset({"queued", "running"})
#: Print states in which a print has ended.
FINAL_PRINT_STATES = frozenset({"completed", "cancelled", "failed", "interrupted", "stopped"})
#: Sequence states in which a sequence has ended.
FINAL_SEQUENCE_STATES = frozenset({"completed", "failed", "aborted", "interrupted"})
#: Calibration-session states in which a session has ended.
FINAL_SESSION_STATES = frozenset({"completed", "failed", "cancelled"})


def operation(method: str, path: str, *, body: str | None = None, query: Sequence[str] = ()) -> Callable[[F], F]:
    """Marks a method as the client's support of one API operation.

    ``body`` names the request schema (``components/schemas``) whose fields
    the method's keyword parameters cover; ``query`` the query parameters
    it takes. Both are checked against the daemon's document by the tests.
    """

    def mark(f: F) -> F:
        f.__recoater_operation__ = (method.upper(), path, body, tuple(query))  # type: ignore[attr-defined]
        return f

    return mark


@dataclass(frozen=True)
class Progress:
    """Where a recoat is, as :meth:`RecoatRun.wait` reports it.

    Attributes:
        run_id: The run.
        state: The run's state (``queued``, ``running``, then how it ended).
        phase: The machine's phase while it runs (``homing``, ``preparing``,
            ``taring``, ``pass``, ``returning``) or ``None``.
        x_mm: The carriage position, mm.
        fraction: How far the pass is along its travel, 0–1 (0 before it
            starts, 1 once it is over).
    """

    run_id: int
    state: str
    phase: str | None
    x_mm: float | None
    fraction: float


@dataclass
class RunsPage:
    """One page of ``GET /api/v1/runs``.

    Attributes:
        runs: The run records, newest first.
        damaged: Runs of this page whose stored record cannot be read back
            (``id``, ``kind``, ``state``, ``created_at``, ``error``).
        next_cursor: The cursor of the next page, ``None`` after the last.
    """

    runs: list[dict[str, Any]]
    damaged: list[dict[str, Any]] = field(default_factory=list)
    next_cursor: str | None = None


class Recoater:
    """A connection to one recoater daemon.

    Args:
        url: The daemon's address, e.g. ``"http://127.0.0.1:8470"``.
        token: An API token (``recoater token new``) when the daemon has
            ``[[auth.tokens]]``; sent as ``Authorization: Bearer``.
        timeout: Seconds to wait for an answer (identification and the
            discrepancy workflow wait as long as they take).

    Methods return the daemon's JSON as dicts (field names as in
    docs/api.md); errors raise :class:`recoater_client.ApiError`
    subclasses carrying the daemon's message and status.
    """

    def __init__(self, url: str, token: str | None = None, *, timeout: float = 30.0) -> None:
        parts = urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise ValueError(f"url must be http://host:port or https://host:port, not {url!r}")
        self.url = urlunsplit((parts.scheme, parts.netloc, "", "", ""))
        self.token = token
        self.timeout = timeout
        headers = {"Accept": "application/json"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout)

    # -- plumbing ---------------------------------------------------------

    def close(self) -> None:
        """Closes the connection pool."""
        self._http.close()

    def __enter__(self) -> Recoater:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Recoater({self.url!r}, token={'…' if self.token else None})"

    @classmethod
    def operations(cls) -> dict[tuple[str, str], dict[str, Any]]:
        """The API operations this client covers: ``(METHOD, path)`` →
        ``{"method": name, "body": schema or None, "query": [...],
        "params": [keyword parameters]}``."""
        import inspect

        out: dict[tuple[str, str], dict[str, Any]] = {}
        for name, member in inspect.getmembers(cls, predicate=inspect.isfunction):
            op = getattr(member, "__recoater_operation__", None)
            if op is None:
                continue
            method, path, body, query = op
            params = [p for p in inspect.signature(member).parameters if p != "self"]
            out[(method, path)] = {"method": name, "body": body, "query": list(query), "params": params}
        return out

    def _request(
        self,
        method: str,
        path: str,
        *,
        json_body: Any = None,
        params: dict[str, Any] | None = None,
        content: bytes | None = None,
        content_type: str | None = None,
        timeout: float | None | object = ...,
        accept: str | None = None,
    ) -> httpx.Response:
        headers: dict[str, str] = {}
        if content_type:
            headers["Content-Type"] = content_type
        if accept:
            headers["Accept"] = accept
        kwargs: dict[str, Any] = {"headers": headers}
        if params:
            kwargs["params"] = {k: v for k, v in params.items() if v is not None}
        if json_body is not None:
            kwargs["content"] = json.dumps(json_body).encode()
            headers.setdefault("Content-Type", "application/json")
        elif content is not None:
            kwargs["content"] = content
        elif method in ("POST", "PUT", "PATCH"):
            # The daemon asks every write for the JSON type (docs/api.md,
            # "Browsers and other hosts"): an action without parameters
            # sends `{}`.
            kwargs["content"] = b"{}"
            headers.setdefault("Content-Type", "application/json")
        if timeout is not ...:
            kwargs["timeout"] = timeout
        r = self._http.request(method, path, **kwargs)
        if r.status_code >= 400:
            try:
                body = r.json()
            except ValueError:
                body = None
            raise error_for(r.status_code, body, method=method, path=path, text=r.text)
        return r

    def _json(self, method: str, path: str, **kw: Any) -> Any:
        return self._request(method, path, **kw).json()

    # -- machine ----------------------------------------------------------

    @operation("GET", "/api/v1/status")
    def status(self) -> dict[str, Any]:
        """The machine's status: ``state``, ``phase``, ``current_run``,
        ``stepper``, ``piezo``, ``blade``, ``link``, ``last_error``."""
        return self._json("GET", "/api/v1/status")

    @operation("POST", "/api/v1/stop")
    def stop(self) -> dict[str, Any]:
        """Stops everything (the safe state: blade up, axis held) and
        empties the job queue; returns ``{"stopped", "aborted_run"}`` once
        the machine is safe. Allowed to every role."""
        return self._json("POST", "/api/v1/stop")

    @operation("POST", "/api/v1/home")
    def home(self) -> dict[str, Any]:
        """Homes the axis with the blade raised."""
        return self._json("POST", "/api/v1/home", timeout=None)

    @operation("POST", "/api/v1/alarm/clear")
    def clear_alarm(self) -> dict[str, Any]:
        """Clears a motion-controller alarm."""
        return self._json("POST", "/api/v1/alarm/clear")

    @operation("GET", "/api/v1/blade")
    def blade(self) -> dict[str, Any]:
        """The blade: ``commanded_height_um`` (``None`` when raised),
        ``commanded_tilt_um``, ``predicted_left_um``, ``predicted_right_um``,
        ``max_level_um``, ``volts``, ``model_id``, ``state_known``."""
        return self._json("GET", "/api/v1/blade")

    @operation("PUT", "/api/v1/blade", body="BladeRequest")
    def set_blade(self, height_um: float, tilt_um: float | None = None) -> dict[str, Any]:
        """Moves the blade to ``height_um`` (µm down from raised) with
        ``tilt_um`` (right − left) through the positioner; returns the
        blade afterwards."""
        body: dict[str, Any] = {"height_um": height_um}
        if tilt_um is not None:
            body["tilt_um"] = tilt_um
        return self._json("PUT", "/api/v1/blade", json_body=body, timeout=None)

    @operation("GET", "/api/v1/blade/model")
    def blade_model(self) -> dict[str, Any]:
        """The positioner model in use and its major loops."""
        return self._json("GET", "/api/v1/blade/model")

    @operation("POST", "/api/v1/blade/identify")
    def identify(self) -> dict[str, Any]:
        """Runs the positioner identification sweep (about 8.5 min of
        device time, axis at home) and returns its report."""
        return self._json("POST", "/api/v1/blade/identify", timeout=None)

    @operation("PUT", "/api/v1/sim/load", body="SimLoad")
    def sim_load(self, mass_g: float, axis: str, position: float) -> dict[str, Any]:
        """Simulated machine only: puts a weight of ``mass_g`` on the blade
        (``axis`` ``"normal"`` or ``"shear"``, ``position`` −1 left … +1
        right)."""
        body = {"mass_g": mass_g, "axis": axis, "position": position}
        return self._json("PUT", "/api/v1/sim/load", json_body=body)

    @operation("DELETE", "/api/v1/sim/load")
    def sim_unload(self) -> dict[str, Any]:
        """Simulated machine only: takes the weight off the blade."""
        return self._json("DELETE", "/api/v1/sim/load")

    @operation("GET", "/api/v1/openapi.json")
    def openapi(self) -> dict[str, Any]:
        """The daemon's OpenAPI document."""
        return self._json("GET", "/api/v1/openapi.json")

    @operation("GET", "/metrics")
    def metrics(self) -> str:
        """The daemon's counters in the Prometheus text format."""
        return self._request("GET", "/metrics", accept="text/plain").text

    # -- recoats and runs -------------------------------------------------

    @operation("POST", "/api/v1/recoats", body="RecoatRequest")
    def recoat(
        self,
        velocity_mm_s: float,
        layer_um: float,
        travel_mm: float | None = None,
        blade_height_um: float | None = None,
        queue: bool = False,
    ) -> RecoatRun:
        """Starts a recoat (with ``queue=True``: queues it behind running
        jobs) and returns its handle; :meth:`RecoatRun.wait` waits for it
        to end. Absent ``travel_mm`` and ``blade_height_um`` take the
        configured ones."""
        body: dict[str, Any] = {"velocity_mm_s": velocity_mm_s, "layer_um": layer_um}
        if travel_mm is not None:
            body["travel_mm"] = travel_mm
        if blade_height_um is not None:
            body["blade_height_um"] = blade_height_um
        if queue:
            body["queue"] = True
        r = self._json("POST", "/api/v1/recoats", json_body=body)
        return RecoatRun(self, int(r["id"]), travel_mm=travel_mm)

    @operation("GET", "/api/v1/recoats/{id}")
    def recoat_record(self, run_id: int) -> dict[str, Any]:
        """The record of a recoat run."""
        return self._json("GET", f"/api/v1/recoats/{int(run_id)}")

    @operation("GET", "/api/v1/recoats/{id}/trace")
    def recoat_trace_csv(self, run_id: int) -> str:
        """A recoat's force trace as the CSV text the daemon stores."""
        return self._request("GET", f"/api/v1/recoats/{int(run_id)}/trace", accept="text/csv").text

    @operation("GET", "/api/v1/runs/{id}")
    def run(self, run_id: int) -> dict[str, Any]:
        """The record of a run of any kind."""
        return self._json("GET", f"/api/v1/runs/{int(run_id)}")

    @operation("GET", "/api/v1/runs/{id}/trace")
    def trace_csv(self, run_id: int) -> str:
        """A run's force trace as the CSV text the daemon stores."""
        return self._request("GET", f"/api/v1/runs/{int(run_id)}/trace", accept="text/csv").text

    @operation("GET", "/api/v1/runs/{id}/trace.json")
    def trace_sidecar(self, run_id: int) -> dict[str, Any]:
        """A trace's sidecar (``trace.json``): columns, calibration, sample
        rate, decimation, tare, device time of ``t_s = 0``."""
        return self._json("GET", f"/api/v1/runs/{int(run_id)}/trace.json")

    def trace(self, run_id: int) -> pd.DataFrame:
        """A run's force trace as a DataFrame: the CSV's columns (names
        carry their units; ``df.attrs["units"]`` states them), the sidecar
        in ``df.attrs`` (see :mod:`recoater_client.trace`)."""
        return _trace.to_dataframe(self.trace_csv(run_id), self.trace_sidecar(run_id), run_id=int(run_id))

    @operation("GET", "/api/v1/runs", query=("kind", "status", "since", "limit", "cursor"))
    def runs(
        self,
        kind: str | None = None,
        status: str | None = None,
        since: str | None = None,
        limit: int | None = None,
        cursor: str | None = None,
    ) -> RunsPage:
        """One page of the run history, newest first: filtered by ``kind``,
        ``status`` (a run state) and ``since`` (RFC 3339 or a date), at most
        ``limit`` (1–1000, default 100) runs after ``cursor``."""
        params = {"kind": kind, "status": status, "since": since, "limit": limit, "cursor": cursor}
        r = self._json("GET", "/api/v1/runs", params=params)
        return RunsPage(runs=r["runs"], damaged=r.get("damaged", []), next_cursor=r.get("next_cursor"))

    def iter_runs(
        self,
        kind: str | None = None,
        status: str | None = None,
        since: str | None = None,
        page_size: int = 100,
    ) -> Iterator[dict[str, Any]]:
        """Every run matching the filters, newest first, page after page."""
        cursor: str | None = None
        while True:
            page = self.runs(kind=kind, status=status, since=since, limit=page_size, cursor=cursor)
            yield from page.runs
            if page.next_cursor is None:
                return
            cursor = page.next_cursor

    def runs_frame(self, kind: str | None = "recoat", status: str | None = None, since: str | None = None) -> pd.DataFrame:
        """The run history as a DataFrame, one row per run: id, kind,
        state, times, the recoat parameters and the force summary (columns
        ``fx_mean_n`` … as in the record's ``summary``)."""
        rows = []
        for r in self.iter_runs(kind=kind, status=status, since=since):
            row = {k: r.get(k) for k in ("id", "kind", "state", "created_at", "finished_at", "print_id", "layer")}
            row.update(r.get("params") or {})
            row.update(r.get("summary") or {})
            rows.append(row)
        return pd.DataFrame(rows)

    # -- prints -----------------------------------------------------------

    @operation("POST", "/api/v1/prints", body="PrintRequest")
    def start_print(
        self,
        layers: int,
        velocity_mm_s: float,
        layer_um: float,
        travel_mm: float | None = None,
        blade_height_um: float | None = None,
        dwell_s: float | None = None,
        monitor: dict[str, Any] | None = None,
        sim: dict[str, Any] | None = None,
    ) -> PrintJob:
        """Queues a print of ``layers`` layers. Without ``dwell_s`` each
        layer waits for :meth:`PrintJob.continue_` (the layer was exposed);
        with it the next layer starts by itself after the dwell."""
        body: dict[str, Any] = {"layers": layers, "velocity_mm_s": velocity_mm_s, "layer_um": layer_um}
        for k, v in (
            ("travel_mm", travel_mm),
            ("blade_height_um", blade_height_um),
            ("dwell_s", dwell_s),
            ("monitor", monitor),
            ("sim", sim),
        ):
            if v is not None:
                body[k] = v
        p = self._json("POST", "/api/v1/prints", json_body=body)
        return PrintJob(self, int(p["id"]), p)

    @operation("GET", "/api/v1/prints")
    def prints(self) -> list[dict[str, Any]]:
        """The newest 100 prints."""
        return self._json("GET", "/api/v1/prints")["prints"]

    @operation("GET", "/api/v1/prints/{id}")
    def get_print(self, print_id: int) -> dict[str, Any]:
        """One print."""
        return self._json("GET", f"/api/v1/prints/{int(print_id)}")

    @operation("GET", "/api/v1/prints/{id}/layers", query=("from", "limit"))
    def print_layers(self, print_id: int, from_: int = 0, limit: int | None = None) -> dict[str, Any]:
        """One page of a print's layers with the layer monitor's verdicts:
        ``{"print_id", "layers", "next_from"}``."""
        params = {"from": from_, "limit": limit}
        return self._json("GET", f"/api/v1/prints/{int(print_id)}/layers", params=params)

    def iter_print_layers(self, print_id: int, page_size: int = 1000) -> Iterator[dict[str, Any]]:
        """Every layer of a print, page after page."""
        start: int | None = 0
        while start is not None:
            page = self.print_layers(print_id, from_=start, limit=page_size)
            yield from page["layers"]
            start = page.get("next_from")

    @operation("POST", "/api/v1/prints/{id}/continue")
    def continue_print(self, print_id: int) -> dict[str, Any]:
        """The layer is exposed: the print goes on with the next layer."""
        return self._json("POST", f"/api/v1/prints/{int(print_id)}/continue")

    @operation("POST", "/api/v1/prints/{id}/pause")
    def pause_print(self, print_id: int) -> dict[str, Any]:
        """Pauses a print between layers (after the layer being recoated)."""
        return self._json("POST", f"/api/v1/prints/{int(print_id)}/pause")

    @operation("POST", "/api/v1/prints/{id}/resume")
    def resume_print(self, print_id: int) -> dict[str, Any]:
        """Resumes a paused print."""
        return self._json("POST", f"/api/v1/prints/{int(print_id)}/resume")

    @operation("POST", "/api/v1/prints/{id}/cancel")
    def cancel_print(self, print_id: int) -> dict[str, Any]:
        """Cancels a print (a layer being recoated is stopped, its trace kept)."""
        return self._json("POST", f"/api/v1/prints/{int(print_id)}/cancel")

    # -- sequences --------------------------------------------------------

    @operation("GET", "/api/v1/sequences/files")
    def sequence_files(self) -> list[dict[str, Any]]:
        """The sequences a request may name: ``[{"name", "size", "modified"}]``."""
        return self._json("GET", "/api/v1/sequences/files")["files"]

    @operation("POST", "/api/v1/sequences", body="SequenceStartRequest")
    def start_sequence(self, name: str | None = None, sequence: str | None = None) -> SequenceJob:
        """Queues a sequence: one of the daemon's sequences directory by
        ``name``, or ``sequence`` given as TOML text (exactly one)."""
        if (name is None) == (sequence is None):
            raise ValueError("give exactly one of name and sequence")
        body = {"name": name} if name is not None else {"sequence": sequence}
        p = self._json("POST", "/api/v1/sequences", json_body=body)
        return SequenceJob(self, int(p["id"]), p)

    @operation("GET", "/api/v1/sequences/{id}")
    def sequence(self, sequence_id: int) -> dict[str, Any]:
        """A sequence's progress and the log of every step done."""
        return self._json("GET", f"/api/v1/sequences/{int(sequence_id)}")

    @operation("POST", "/api/v1/sequences/{id}/confirm")
    def confirm_sequence(self, sequence_id: int) -> dict[str, Any]:
        """Confirms the prompt a sequence waits at."""
        return self._json("POST", f"/api/v1/sequences/{int(sequence_id)}/confirm")

    @operation("POST", "/api/v1/sequences/{id}/cancel")
    def cancel_sequence(self, sequence_id: int) -> dict[str, Any]:
        """Cancels a queued or running sequence."""
        return self._json("POST", f"/api/v1/sequences/{int(sequence_id)}/cancel")

    # -- calibration ------------------------------------------------------

    @operation("POST", "/api/v1/calibration/sequence", body="CalibrationStartRequest")
    def start_calibration(self, name: str | None = None, sequence: str | None = None) -> CalibrationSession:
        """Starts a guided weight calibration: the configured sequence, or
        one named from the sequences directory, or ``sequence`` as TOML
        text (at most one of the two)."""
        if name is not None and sequence is not None:
            raise ValueError("give at most one of name and sequence")
        body: dict[str, Any] = {}
        if name is not None:
            body["name"] = name
        if sequence is not None:
            body["sequence"] = sequence
        s = self._json("POST", "/api/v1/calibration/sequence", json_body=body)
        return CalibrationSession(self, s)

    @operation("GET", "/api/v1/calibration/sequence")
    def calibration(self) -> dict[str, Any]:
        """The latest calibration session."""
        return self._json("GET", "/api/v1/calibration/sequence")

    @operation("POST", "/api/v1/calibration/sequence/confirm")
    def confirm_calibration(self) -> dict[str, Any]:
        """Confirms the session's prompt and takes the reading; returns the
        session afterwards."""
        return self._json("POST", "/api/v1/calibration/sequence/confirm", timeout=None)

    @operation("DELETE", "/api/v1/calibration/sequence")
    def cancel_calibration(self) -> dict[str, Any]:
        """Cancels the open session (its readings stay)."""
        return self._json("DELETE", "/api/v1/calibration/sequence")

    # -- discrepancy ------------------------------------------------------

    @operation("POST", "/api/v1/discrepancy", body="DiscrepancyRequest")
    def discrepancy(
        self,
        runs: Sequence[int] | None = None,
        dataset: dict[str, Any] | None = None,
        seed: int | None = None,
        progress: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        """Runs the discrepancy workflow on stored ``runs`` (ids, in time
        order) or on an inline ``dataset`` (exactly one), and returns its
        report (``id``, ``verdict``, …; docs/discrepancy.md).

        ``progress`` is called from a background thread with each
        ``discrepancy`` message of the live stream while the request runs
        (``state``, and ``dem`` {``done``, ``total``, ``eta_s``, …} while a
        powder dataset's DEM runs): the daemon's latest discrepancy run,
        which is this one unless another client started one at the same
        time."""
        if (runs is None) == (dataset is None):
            raise ValueError("give exactly one of runs and dataset")
        body: dict[str, Any] = {"runs": [int(r) for r in runs]} if runs is not None else {"dataset": dataset}
        if seed is not None:
            body["seed"] = seed
        if progress is None:
            return self._json("POST", "/api/v1/discrepancy", json_body=body, timeout=None)
        with _Follower(self, progress):
            return self._json("POST", "/api/v1/discrepancy", json_body=body, timeout=None)

    @operation("GET", "/api/v1/discrepancy/{id}/{file}")
    def discrepancy_file(self, report_id: str, file: str = "report.md") -> str:
        """A file of a discrepancy report: ``report.json``, ``report.md`` or ``fit.svg``."""
        path = f"/api/v1/discrepancy/{quote(str(report_id), safe='')}/{quote(file, safe='')}"
        return self._request("GET", path, accept="*/*").text

    # -- live stream ------------------------------------------------------

    def _stream_url(self) -> str:
        parts = urlsplit(self.url)
        scheme = "wss" if parts.scheme == "https" else "ws"
        return urlunsplit((scheme, parts.netloc, "/api/v1/stream", "", ""))

    def _stream_headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    @operation("GET", "/api/v1/stream")
    def stream(self, types: Sequence[str] | None = None, timeout: float | None = None) -> Iterator[dict[str, Any]]:
        """The live stream as a generator of messages (dicts with ``type``
        ``status``, ``samples``, ``layer``, ``layers_missed`` or
        ``sequence``; docs/api.md, "Live stream"), only the given ``types``
        if named. ``timeout``: give up (``WaitTimeout``) when no message
        arrives for that long. Closing the generator closes the stream."""
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        wanted = set(types) if types else None
        try:
            ws = connect(self._stream_url(), additional_headers=self._stream_headers(), open_timeout=self.timeout)
        except InvalidStatus as e:
            raise _stream_refused(e) from None
        with ws:
            while True:
                try:
                    raw = ws.recv(timeout=timeout)
                except TimeoutError:
                    raise WaitTimeout(f"no stream message within {timeout} s") from None
                msg = json.loads(raw)
                if wanted is None or msg.get("type") in wanted:
                    yield msg

    async def astream(self, types: Sequence[str] | None = None) -> AsyncIterator[dict[str, Any]]:
        """The live stream as an async iterator of messages (as :meth:`stream`)::

            async for msg in client.astream(types=["samples"]):
                ...
        """
        from websockets.asyncio.client import connect
        from websockets.exceptions import InvalidStatus

        wanted = set(types) if types else None
        try:
            ws = await connect(self._stream_url(), additional_headers=self._stream_headers(), open_timeout=self.timeout)
        except InvalidStatus as e:
            raise _stream_refused(e) from None
        async with ws:
            async for raw in ws:
                msg = json.loads(raw)
                if wanted is None or msg.get("type") in wanted:
                    yield msg


class _Follower:
    """Reads the live stream's ``discrepancy`` messages in a thread while
    the caller waits for its request; the stream is open (its first status
    message read) before the request is sent."""

    def __init__(self, client: Recoater, progress: Callable[[dict[str, Any]], None]) -> None:
        import threading

        from websockets.sync.client import connect

        self._progress = progress
        self._stop = threading.Event()
        self._ended = threading.Event()
        conn = connect(client._stream_url(), additional_headers=client._stream_headers(), open_timeout=client.timeout)
        self._ws = conn.__enter__()
        self._ws.recv(timeout=client.timeout)  # the status sent on connecting
        self._thread = threading.Thread(target=self._run, daemon=True, name="recoater-discrepancy")

    def __enter__(self) -> _Follower:
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                raw = self._ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - the stream closed: nothing more to report
                return
            msg = json.loads(raw)
            if msg.get("type") == "discrepancy":
                self._progress(msg["progress"])
                if (msg["progress"] or {}).get("state") in ("done", "failed"):
                    self._ended.set()

    def __exit__(self, *exc: object) -> None:
        # The last message (how the run ended) is sent before the answer:
        # wait for the reader to pass it on (bounded, should the stream
        # have dropped it for a slow reader).
        self._ended.wait(timeout=10)
        self._stop.set()
        self._thread.join(timeout=5)
        self._ws.__exit__(None, None, None)


def _stream_refused(e: Any) -> Exception:
    resp = e.response
    try:
        body = json.loads(resp.body) if resp.body else None
    except ValueError:
        body = None
    return error_for(resp.status_code, body, method="GET", path="/api/v1/stream", text=(resp.body or b"").decode(errors="replace"))


def _poll(get: Callable[[], dict[str, Any]], done: Callable[[dict[str, Any]], bool], timeout: float | None, what: str, poll_s: float) -> dict[str, Any]:
    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        obj = get()
        if done(obj):
            return obj
        if deadline is not None and time.monotonic() > deadline:
            raise WaitTimeout(f"{what} did not finish within {timeout} s (state {obj.get('state')})")
        time.sleep(poll_s)


class RecoatRun:
    """A recoat the daemon accepted: its id, its record, its trace."""

    def __init__(self, client: Recoater, run_id: int, *, travel_mm: float | None = None) -> None:
        self.client = client
        self.id = run_id
        self._travel_mm = travel_mm

    def __repr__(self) -> str:
        return f"RecoatRun({self.id})"

    def record(self) -> dict[str, Any]:
        """The run record as stored now."""
        return self.client.recoat_record(self.id)

    def wait(
        self,
        timeout: float | None = None,
        progress: Callable[[Progress], None] | None = None,
        *,
        poll_s: float = 0.1,
        check: bool = True,
    ) -> dict[str, Any]:
        """Waits until the run has ended and returns its record.

        ``progress`` is called with a :class:`Progress` whenever the state,
        phase or carriage position changes. With ``check`` (the default) a
        run that did not complete raises :class:`RunFailed` carrying the
        record; ``timeout`` raises :class:`WaitTimeout`.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        last: Progress | None = None
        travel = self._travel_mm
        while True:
            rec = self.record()
            if travel is None and rec.get("params"):
                travel = rec["params"].get("travel_mm")
            state = rec["state"]
            if progress is not None:
                phase = None
                x = None
                if state == "running":
                    st = self.client.status()
                    if st.get("current_run") == self.id:
                        phase = st.get("phase")
                        x = st.get("stepper", {}).get("position_mm")
                p = _progress(self.id, state, phase, x, travel, last)
                if p != last:
                    progress(p)
                    last = p
            if state not in ACTIVE_RUN_STATES:
                if check and state != "completed":
                    raise RunFailed(rec)
                return rec
            if deadline is not None and time.monotonic() > deadline:
                raise WaitTimeout(f"recoat {self.id} did not end within {timeout} s (state {state})")
            time.sleep(poll_s)

    def trace(self) -> pd.DataFrame:
        """The recoat's force trace as a DataFrame (see :meth:`Recoater.trace`)."""
        csv = self.client.recoat_trace_csv(self.id)
        return _trace.to_dataframe(csv, self.client.trace_sidecar(self.id), run_id=self.id)

    def plot_trace(self, ax: Any = None, **kw: Any) -> Any:
        """Plots the trace (:func:`recoater_client.plot_trace`)."""
        return _trace.plot_trace(self.trace(), ax, **kw)


def _progress(run_id: int, state: str, phase: str | None, x: float | None, travel: float | None, last: Progress | None) -> Progress:
    if state not in ACTIVE_RUN_STATES:
        fraction = 1.0 if state == "completed" else (last.fraction if last else 0.0)
    elif phase == "pass" and x is not None and travel:
        fraction = min(max(x / travel, 0.0), 1.0)
    elif phase == "returning":
        fraction = 1.0
    else:
        fraction = last.fraction if last else 0.0
    return Progress(run_id, state, phase, x, fraction)


class PrintJob:
    """A print the daemon queued."""

    def __init__(self, client: Recoater, print_id: int, snapshot: dict[str, Any] | None = None) -> None:
        self.client = client
        self.id = print_id
        self.snapshot = snapshot or {}

    def __repr__(self) -> str:
        return f"PrintJob({self.id}, state={self.snapshot.get('state')!r})"

    def refresh(self) -> dict[str, Any]:
        """The print as stored now (also kept in ``snapshot``)."""
        self.snapshot = self.client.get_print(self.id)
        return self.snapshot

    @property
    def state(self) -> str:
        """The state of the last snapshot."""
        return str(self.snapshot.get("state"))

    def layers(self) -> list[dict[str, Any]]:
        """Every layer so far with its run and the layer monitor's verdict."""
        return list(self.client.iter_print_layers(self.id))

    def continue_(self) -> dict[str, Any]:
        """The layer is exposed: start the next."""
        self.snapshot = self.client.continue_print(self.id)
        return self.snapshot

    def pause(self) -> dict[str, Any]:
        """Pause between layers."""
        self.snapshot = self.client.pause_print(self.id)
        return self.snapshot

    def resume(self) -> dict[str, Any]:
        """Resume a paused print."""
        self.snapshot = self.client.resume_print(self.id)
        return self.snapshot

    def cancel(self) -> dict[str, Any]:
        """Cancel the print."""
        self.snapshot = self.client.cancel_print(self.id)
        return self.snapshot

    def wait_for(self, states: str | Sequence[str], timeout: float | None = None, *, poll_s: float = 0.1) -> dict[str, Any]:
        """Waits until the print is in one of ``states`` (or has ended). A
        print that reads ``waiting`` with a continue already requested is
        not waiting any more: its next layer is about to start."""
        want = {states} if isinstance(states, str) else set(states)

        def done(p: dict[str, Any]) -> bool:
            if p["state"] == "waiting" and p.get("continue_requested"):
                return False
            return p["state"] in want or p["state"] in FINAL_PRINT_STATES

        self.snapshot = _poll(self.refresh, done, timeout, f"print {self.id}", poll_s)
        return self.snapshot

    def run_layers(self, timeout: float | None = None, on_layer: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
        """Drives the print to its end: continues after every layer
        (``on_layer`` is called with the print first, e.g. to expose it),
        and returns the final print."""
        answered = -1

        def ready(p: dict[str, Any]) -> bool:
            # A layer not answered yet: after a continue the print reads
            # `waiting` (with `continue_requested`) until the next layer starts.
            fresh = p["state"] == "waiting" and p.get("next_layer", 0) > answered and not p.get("continue_requested")
            return fresh or p["state"] in FINAL_PRINT_STATES

        while True:
            p = _poll(self.refresh, ready, timeout, f"print {self.id}", 0.05)
            self.snapshot = p
            if p["state"] in FINAL_PRINT_STATES:
                return p
            if on_layer is not None:
                on_layer(p)
            answered = int(p.get("next_layer", 0))
            try:
                self.continue_()
            except Conflict:
                # Paused or ended in between: look again.
                continue


class SequenceJob:
    """A sequence the daemon queued."""

    def __init__(self, client: Recoater, sequence_id: int, snapshot: dict[str, Any] | None = None) -> None:
        self.client = client
        self.id = sequence_id
        self.snapshot = snapshot or {}

    def __repr__(self) -> str:
        return f"SequenceJob({self.id}, state={self.snapshot.get('state')!r})"

    def progress(self) -> dict[str, Any]:
        """The progress as stored now: ``state``, ``step`` of ``steps``,
        ``current``, ``prompt``, ``log``, …"""
        self.snapshot = self.client.sequence(self.id)
        return self.snapshot

    def confirm(self) -> dict[str, Any]:
        """Confirms the prompt the sequence waits at."""
        self.snapshot = self.client.confirm_sequence(self.id)
        return self.snapshot

    def cancel(self) -> dict[str, Any]:
        """Cancels the sequence."""
        self.snapshot = self.client.cancel_sequence(self.id)
        return self.snapshot

    def follow(
        self,
        on_prompt: Callable[[dict[str, Any]], bool] | None = None,
        on_progress: Callable[[dict[str, Any]], None] | None = None,
        timeout: float | None = None,
        *,
        poll_s: float = 0.1,
    ) -> dict[str, Any]:
        """Follows the sequence to its end and returns its final progress.

        ``on_progress`` is called whenever the progress changes. At a
        prompt, ``on_prompt(progress)`` is asked: ``True`` confirms it,
        ``False`` cancels the sequence. Without ``on_prompt`` a prompt
        returns the progress as it stands (state ``waiting_for_operator``)
        for the caller to answer: nothing is confirmed on an operator's
        behalf unless asked.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        last: dict[str, Any] | None = None
        while True:
            p = self.progress()
            if on_progress is not None and p != last:
                on_progress(p)
            last = p
            if p["state"] in FINAL_SEQUENCE_STATES:
                return p
            if p["state"] == "waiting_for_operator":
                if on_prompt is None:
                    return p
                if on_prompt(p):
                    self.confirm()
                else:
                    return self.cancel()
                continue
            if deadline is not None and time.monotonic() > deadline:
                raise WaitTimeout(f"sequence {self.id} did not end within {timeout} s (state {p['state']})")
            time.sleep(poll_s)


class CalibrationSession:
    """A guided weight-calibration session (one open at a time)."""

    def __init__(self, client: Recoater, snapshot: dict[str, Any]) -> None:
        self.client = client
        self.snapshot = snapshot

    def __repr__(self) -> str:
        return f"CalibrationSession(state={self.snapshot.get('state')!r}, step={self.snapshot.get('step')})"

    @property
    def state(self) -> str:
        """The state of the last snapshot."""
        return str(self.snapshot.get("state"))

    @property
    def prompt(self) -> str | None:
        """What the operator is asked to do now (``None`` once ended)."""
        return self.snapshot.get("prompt")

    @property
    def current(self) -> dict[str, Any] | None:
        """The step waited at: ``axis``, ``position``, ``mass_g``, ``prompt``."""
        return self.snapshot.get("current")

    def refresh(self) -> dict[str, Any]:
        """The session as stored now."""
        self.snapshot = self.client.calibration()
        return self.snapshot

    def confirm(self) -> dict[str, Any]:
        """The weight is in place: take the reading."""
        self.snapshot = self.client.confirm_calibration()
        return self.snapshot

    def cancel(self) -> dict[str, Any]:
        """Cancels the session; its readings stay on disk."""
        self.snapshot = self.client.cancel_calibration()
        return self.snapshot

    def run(self, place_weight: Callable[[dict[str, Any]], None]) -> dict[str, Any]:
        """Works through every prompt: ``place_weight(current)`` is called
        for each step (put the weight on, or take it off when ``mass_g`` is
        0), then the reading is taken. Returns the ended session; its
        ``result`` holds the fitted calibration."""
        while self.state == "waiting_for_operator":
            place_weight(self.current or {})
            self.confirm()
        return self.snapshot

    @staticmethod
    def simulated_weights(client: Recoater) -> Callable[[dict[str, Any]], None]:
        """A ``place_weight`` for the simulated machine: puts each weight on
        (``PUT /api/v1/sim/load``) or takes it off."""

        def place(step: dict[str, Any]) -> None:
            mass = float(step.get("mass_g") or 0.0)
            if mass == 0.0:
                client.sim_unload()
            else:
                client.sim_load(mass, step["axis"], float(step["position"]))

        return place
