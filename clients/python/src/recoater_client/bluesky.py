"""Ophyd devices for Bluesky plans (needs the ``bluesky`` extra).

:class:`RecoaterDevice` is the machine as a Bluesky detector with
positioners:

- ``dev.blade``: the blade height, µm down from raised, a settable
  positioner (``bps.mv(dev.blade, 20)`` moves the blade through the daemon's
  positioner, ``PUT /api/v1/blade``); the next recoat runs at that height.
- ``dev.velocity``: the recoat velocity, mm/s, settable (a scan axis like
  the blade height); ``dev.layer_um`` and ``dev.travel_mm`` likewise, read
  as configuration.
- ``dev.trigger()`` runs one recoat at the set height and velocity; when it
  has ended the force summary is in the signals ``fx_mean_n``, ``fx_max_n``,
  ``fx_std_n``, ``fz_mean_n``, ``fz_max_n``, ``fz_std_n``, ``samples`` and
  ``run_id``, which ``read()`` returns: one Bluesky event per recoat.

:class:`RecoatFlyer` is a recoat as a flyer: ``kickoff`` starts it,
``complete`` waits for its end, ``collect`` gives every row of its force
trace as an event of the ``trace`` stream.

A failed recoat or move fails its status with the daemon's exception (the
message, status and field). ``stop()`` (which the RunEngine calls with
``success=False`` on the devices a failed or aborted plan moved) sends
``POST /api/v1/stop``: the machine's safe state, and the job queue emptied.
At the normal end of a plan (``success=True``) nothing is sent.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

from ophyd import Component as Cpt
from ophyd import Device, Kind, Signal
from ophyd.positioner import SoftPositioner
from ophyd.status import DeviceStatus, Status

from .client import Recoater, RecoatRun
from .errors import RecoaterError

#: The force summary fields of a run record, each a signal of the device.
SUMMARY_FIELDS = ("fx_mean_n", "fx_max_n", "fx_std_n", "fz_mean_n", "fz_max_n", "fz_std_n")


def _in_thread(status: Any, work: Any) -> None:
    def run() -> None:
        try:
            work()
        except Exception as e:  # noqa: BLE001 - handed to the status, which re-raises it in the plan
            status.set_exception(e)
        else:
            status.set_finished()

    threading.Thread(target=run, daemon=True, name="recoater-status").start()


class BladeHeight(SoftPositioner):
    """The blade height as a positioner: µm down from raised, limits from
    the positioner model's reach (``max_level_um``). A move is
    ``PUT /api/v1/blade`` (tilt kept); its position afterwards is the level
    the model predicts (mean of left and right)."""

    def __init__(self, *args: Any, client: Recoater | None = None, **kwargs: Any) -> None:
        self._client = client
        kwargs.setdefault("egu", "um")
        super().__init__(*args, **kwargs)
        self._position = 0.0

    @property
    def client(self) -> Recoater:
        c = self._client or getattr(self.parent, "client", None)
        if c is None:
            raise RecoaterError("BladeHeight has no client (give client= or put it in a RecoaterDevice)")
        return c

    @property
    def limits(self) -> tuple[float, float]:
        return self._limits

    def refresh(self) -> float:
        """Reads the blade from the daemon and returns its predicted level."""
        b = self.client.blade()
        self._limits = (0.0, float(b["max_level_um"]))
        level = 0.5 * (float(b["predicted_left_um"]) + float(b["predicted_right_um"]))
        self._set_position(level)
        return level

    def _setup_move(self, position: float, status: Any) -> None:
        # A move the daemon refuses moved nothing, and one that fails on the
        # machine has already put it in its safe state: a failed move must
        # not also stop the machine (which would end another client's
        # print), so the status does not call stop() on failure.
        status._call_stop_on_failure = False
        self._run_subs(sub_type=self.SUB_START, timestamp=time.time())
        self._started_moving = True
        self._moving = True

        def work() -> None:
            try:
                b = self.client.set_blade(float(position))
            except Exception as e:  # noqa: BLE001 - the daemon's refusal goes to the status
                self._moving = False
                status.set_exception(e)
                return
            level = 0.5 * (float(b["predicted_left_um"]) + float(b["predicted_right_um"]))
            self._set_position(level)
            self._moving = False
            self._done_moving(success=True)

        threading.Thread(target=work, daemon=True, name="recoater-blade").start()

    def stop(self, *, success: bool = False) -> None:
        """Bluesky's stop. ``success=False`` (a plan that failed or was
        aborted, or a stop asked for): the machine's safe state,
        ``POST /api/v1/stop``. ``success=True`` (the RunEngine's call on
        every mover at the normal end of a plan): nothing, the blade stays
        where the plan put it."""
        if not success:
            self.client.stop()


class _Setpoint(Signal):
    """A soft setting that refuses values outside ``limits``."""

    def __init__(self, *args: Any, limits: tuple[float, float] = (float("-inf"), float("inf")), units: str = "", **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._lim = limits
        self._units = units

    @property
    def limits(self) -> tuple[float, float]:
        return self._lim

    def check_value(self, value: Any) -> None:
        lo, hi = self._lim
        if not (lo <= float(value) <= hi):
            raise ValueError(f"{self.name} = {value} is outside {lo}–{hi} {self._units}")

    def set(self, value: Any, **kwargs: Any) -> Any:
        # Refused at once, in the caller's thread, rather than later in the
        # status.
        self.check_value(value)
        return super().set(value, **kwargs)

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d[self.name]["units"] = self._units
        return d


class RecoaterDevice(Device):
    """The recoater as a Bluesky device. ``RecoaterDevice(client,
    name="recoater")``; see the module's description."""

    blade = Cpt(BladeHeight, kind=Kind.hinted)
    velocity = Cpt(_Setpoint, value=10.0, limits=(5.0, 150.0), units="mm/s", kind=Kind.hinted)
    layer_um = Cpt(_Setpoint, value=50.0, limits=(20.0, 200.0), units="um", kind=Kind.config)
    travel_mm = Cpt(_Setpoint, value=310.0, limits=(0.0, 10_000.0), units="mm", kind=Kind.config)

    run_id = Cpt(Signal, value=-1, kind=Kind.normal)
    samples = Cpt(Signal, value=0, kind=Kind.normal)
    fx_mean_n = Cpt(Signal, value=float("nan"), kind=Kind.hinted)
    fx_max_n = Cpt(Signal, value=float("nan"), kind=Kind.normal)
    fx_std_n = Cpt(Signal, value=float("nan"), kind=Kind.normal)
    fz_mean_n = Cpt(Signal, value=float("nan"), kind=Kind.hinted)
    fz_max_n = Cpt(Signal, value=float("nan"), kind=Kind.normal)
    fz_std_n = Cpt(Signal, value=float("nan"), kind=Kind.normal)

    def __init__(self, client: Recoater, *, timeout: float | None = 600.0, **kwargs: Any) -> None:
        self.client = client
        self.recoat_timeout = timeout
        super().__init__(**kwargs)
        self.last_run: RecoatRun | None = None

    def stage(self) -> list[Any]:
        """Before a plan: reads the blade (its limits from the model) and homes
        the axis if it is not homed."""
        self.blade.refresh()
        if not self.client.status()["stepper"]["homed"]:
            self.client.home()
        return super().stage()

    def trigger(self) -> DeviceStatus:
        """Runs one recoat at the set blade height, velocity, layer and
        travel; the status ends when the run has ended, failed (with the
        run's message) unless it completed."""
        # As for a move: a refused or failed recoat does not stop the machine.
        status = DeviceStatus(self, call_stop_on_failure=False)

        def work() -> None:
            run = self.client.recoat(
                velocity_mm_s=float(self.velocity.get()),
                layer_um=float(self.layer_um.get()),
                travel_mm=float(self.travel_mm.get()),
                blade_height_um=float(self.blade.position),
            )
            self.last_run = run
            rec = run.wait(timeout=self.recoat_timeout)
            self.run_id.put(rec["id"])
            summary = rec.get("summary") or {}
            self.samples.put(int(summary.get("samples", 0)))
            for k in SUMMARY_FIELDS:
                getattr(self, k).put(float(summary.get(k, float("nan"))))

        _in_thread(status, work)
        return status

    def stop(self, *, success: bool = False) -> None:
        """Bluesky's stop: with ``success=False`` (a failed or aborted
        plan, or a stop asked for) the machine's safe state; nothing at the
        normal end of a plan (as :meth:`BladeHeight.stop`)."""
        if not success:
            self.client.stop()


class RecoatFlyer:
    """A recoat as a Bluesky flyer: ``bp.fly([flyer])`` runs one recoat and
    records its force trace, row by row, in the ``trace`` stream (columns as
    the trace CSV, units in the descriptor)."""

    def __init__(
        self,
        client: Recoater,
        *,
        velocity_mm_s: float,
        layer_um: float,
        travel_mm: float | None = None,
        blade_height_um: float | None = None,
        name: str = "recoat",
        timeout: float | None = 600.0,
    ) -> None:
        self.client = client
        self.name = name
        self.parent = None
        self.params: dict[str, float | None] = {
            "velocity_mm_s": velocity_mm_s,
            "layer_um": layer_um,
            "travel_mm": travel_mm,
            "blade_height_um": blade_height_um,
        }
        self.timeout = timeout
        self.run: RecoatRun | None = None
        self._record: dict[str, Any] | None = None

    def kickoff(self) -> Status:
        """Starts the recoat; done once the daemon has accepted it."""
        st = Status(obj=self)

        def work() -> None:
            self._record = None
            p = self.params
            self.run = self.client.recoat(
                velocity_mm_s=float(p["velocity_mm_s"] or 0.0),
                layer_um=float(p["layer_um"] or 0.0),
                travel_mm=p["travel_mm"],
                blade_height_um=p["blade_height_um"],
            )

        _in_thread(st, work)
        return st

    def complete(self) -> Status:
        """Done when the recoat has ended (failed unless it completed)."""
        st = Status(obj=self)

        def work() -> None:
            if self.run is None:
                raise RecoaterError("complete() before kickoff()")
            self._record = self.run.wait(timeout=self.timeout)

        _in_thread(st, work)
        return st

    def describe_collect(self) -> dict[str, dict[str, Any]]:
        """The ``trace`` stream's data keys: the trace's columns with units."""
        from .trace import UNITS

        keys = {
            f"{self.name}_{c}": {"source": f"recoater:trace:{c}", "dtype": "number", "shape": [], "units": u}
            for c, u in UNITS.items()
        }
        return {"trace": keys}

    def collect(self) -> Iterator[dict[str, Any]]:
        """Every row of the trace as an event. An event's ``time`` is the
        run's wall-clock start (``started_at``) plus the row's ``t_s``; on
        the simulated machine, whose clock runs ``time_scale`` times faster,
        the rows are closer together than that says, and ``t_s`` itself is
        the device time."""
        if self.run is None:
            return
        from datetime import datetime

        from .trace import UNITS

        df = self.run.trace()
        record = self._record or self.run.record()
        started = record.get("started_at") or record.get("created_at")
        t_start = datetime.fromisoformat(started.replace("Z", "+00:00")).timestamp() if started else time.time()
        cols = [c for c in df.columns if c in UNITS]
        for row in df[cols].itertuples(index=False):
            values = dict(zip(cols, row))
            data = {f"{self.name}_{c}": float(v) for c, v in values.items()}
            t = t_start + float(values["t_s"])
            yield {"time": t, "data": data, "timestamps": {k: t for k in data}}

    def read_configuration(self) -> dict[str, Any]:
        """The recoat's parameters and, once ended, its run id."""
        now = time.time()
        out = {f"{self.name}_{k}": {"value": v if v is not None else float("nan"), "timestamp": now} for k, v in self.params.items()}
        out[f"{self.name}_run_id"] = {"value": self.run.id if self.run else -1, "timestamp": now}
        return out

    def describe_configuration(self) -> dict[str, Any]:
        """Data keys of :meth:`read_configuration`."""
        return {k: {"source": "recoater:params", "dtype": "number", "shape": []} for k in self.read_configuration()}

    def stop(self, *, success: bool = False) -> None:
        """A failed or aborted plan (``success=False``): the machine's safe
        state."""
        if not success:
            self.client.stop()
