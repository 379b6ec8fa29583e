"""Python client of the recoater daemon (docs/python.md).

>>> from recoater_client import Recoater
>>> r = Recoater("http://127.0.0.1:8470", token="…")
>>> run = r.recoat(velocity_mm_s=50, layer_um=50)
>>> run.wait()["summary"]["fx_mean_n"]
>>> df = run.trace()          # pandas, units in df.attrs["units"]

The Bluesky devices are in :mod:`recoater_client.bluesky` (``bluesky``
extra); :func:`plot_trace` needs matplotlib (``plot`` extra).
"""

from .client import (
    CalibrationSession,
    PrintJob,
    Progress,
    Recoater,
    RecoatRun,
    RunsPage,
    SequenceJob,
)
from .errors import (
    ApiError,
    BadRequest,
    Conflict,
    Forbidden,
    InsufficientStorage,
    NotFound,
    PayloadTooLarge,
    RecoaterError,
    RunFailed,
    Unauthorized,
    Unavailable,
    ValidationError,
    WaitTimeout,
)
from .trace import UNITS, plot_trace, to_dataframe

__version__ = "0.1.0"

__all__ = [
    "ApiError",
    "BadRequest",
    "CalibrationSession",
    "Conflict",
    "Forbidden",
    "InsufficientStorage",
    "NotFound",
    "PayloadTooLarge",
    "PrintJob",
    "Progress",
    "Recoater",
    "RecoatRun",
    "RecoaterError",
    "RunFailed",
    "RunsPage",
    "SequenceJob",
    "UNITS",
    "Unauthorized",
    "Unavailable",
    "ValidationError",
    "WaitTimeout",
    "plot_trace",
    "to_dataframe",
]
