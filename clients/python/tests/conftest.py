"""Fixtures: a real `recoater serve` on the simulated machine, on a free port,
with API tokens on, for the whole session.

The binary is `$RECOATER_BIN`, else `$CARGO_TARGET_DIR/debug/recoater`, else
the repository's `target/debug/recoater` (build it with `cargo build --bin
recoater`). The daemon runs from the repository root, as its default
configuration's relative paths (the positioner model, the sequences
directory) expect.
"""

from __future__ import annotations

import functools
import inspect
import os
import secrets
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from recoater_client import CalibrationSession, PrintJob, Recoater, RecoatRun, SequenceJob

# Every public method of the client and its handles is counted when called;
# a full run of the suite fails if one was never used (see
# pytest_sessionfinish).
CALLED: set[str] = set()
PUBLIC: set[str] = set()


def _count_calls(cls: type) -> None:
    for name, f in list(vars(cls).items()):
        if name.startswith("_") or not inspect.isfunction(f):
            continue
        key = f"{cls.__name__}.{name}"
        PUBLIC.add(key)

        @functools.wraps(f)
        def counted(*args, __f=f, __key=key, **kwargs):  # type: ignore[no-untyped-def]
            CALLED.add(__key)
            return __f(*args, **kwargs)

        setattr(cls, name, counted)


for _cls in (Recoater, RecoatRun, PrintJob, SequenceJob, CalibrationSession):
    _count_calls(_cls)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """On a full, passing run: every public method was exercised."""
    opt = session.config.option
    here = Path(__file__).resolve().parent
    whole_dir = all(Path(a).resolve() == here for a in session.config.args)
    full = not opt.keyword and not opt.markexpr and not opt.lf and whole_dir
    if exitstatus != 0 or not full or session.testscollected == 0:
        return
    missing = sorted(PUBLIC - CALLED)
    if missing:
        session.config.get_terminal_writer().line(f"client methods no test called: {missing}", red=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED

REPO = Path(__file__).resolve().parents[3]

#: Device time runs this much faster than wall time in the test daemons.
TIME_SCALE = 20.0


def recoater_bin() -> Path:
    candidates = []
    if os.environ.get("RECOATER_BIN"):
        candidates.append(Path(os.environ["RECOATER_BIN"]))
    if os.environ.get("CARGO_TARGET_DIR"):
        candidates.append(Path(os.environ["CARGO_TARGET_DIR"]) / "debug" / "recoater")
    candidates.append(REPO / "target" / "debug" / "recoater")
    for c in candidates:
        if c.is_file() and os.access(c, os.X_OK):
            return c
    pytest.exit(
        "no recoater binary: build it with `cargo build --bin recoater` or set RECOATER_BIN "
        f"(looked at {', '.join(map(str, candidates))})",
        returncode=2,
    )
    raise AssertionError  # unreachable


def token_hash(binary: Path, token: str) -> str:
    out = subprocess.run([str(binary), "token", "hash"], input=token, capture_output=True, text=True, check=True)
    return out.stdout.strip().split()[-1]


@dataclass
class Daemon:
    """A running daemon: its URL, tokens, data directory and process."""

    url: str
    operator_token: str
    viewer_token: str
    data_dir: Path
    proc: subprocess.Popen[str]
    log: Path

    def client(self, role: str = "operator") -> Recoater:
        token = {"operator": self.operator_token, "viewer": self.viewer_token, "none": None}[role]
        return Recoater(self.url, token=token)


def start_daemon(tmp: Path, *, tokens: bool = True, time_scale: float = TIME_SCALE) -> Daemon:
    binary = recoater_bin()
    op, viewer = "op-" + secrets.token_hex(16), "view-" + secrets.token_hex(16)
    text = (REPO / "config" / "default.toml").read_text()
    if tokens:
        for name, role, tok in (("pytest operator", "operator", op), ("pytest viewer", "viewer", viewer)):
            text += f'\n[[auth.tokens]]\nname = "{name}"\nrole = "{role}"\nsha256 = "{token_hash(binary, tok)}"\n'
    tmp.mkdir(parents=True, exist_ok=True)
    config = tmp / "recoater.toml"
    config.write_text(text)
    data = tmp / "data"
    log = tmp / "daemon.log"
    env = dict(os.environ, RUST_LOG="warn")
    cache = os.environ.get("RECOATER_DEM_CACHE")
    if not cache:
        cache = str(binary.parent.parent / "tmp" / "dem-cache")
    env["RECOATER_DEM_CACHE"] = cache
    proc = subprocess.Popen(
        [
            str(binary),
            "serve",
            "--config",
            str(config),
            "--port",
            "0",
            "--data-dir",
            str(data),
            "--time-scale",
            str(time_scale),
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=log.open("w"),
        text=True,
    )
    assert proc.stdout is not None
    first = proc.stdout.readline().strip()
    prefix = "recoater listening on "
    if not first.startswith(prefix):
        proc.kill()
        sys.stderr.write(log.read_text())
        raise RuntimeError(f"the daemon did not start: {first!r}")
    # Keep draining stdout so the daemon never blocks on a full pipe.
    threading.Thread(target=proc.stdout.read, daemon=True).start()
    return Daemon(first[len(prefix) :], op, viewer, data, proc, log)


def stop_daemon(d: Daemon) -> None:
    d.proc.terminate()
    try:
        d.proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        d.proc.kill()
        d.proc.wait()


@pytest.fixture(scope="session")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    """The session's daemon, tokens on (operator and viewer)."""
    d = start_daemon(tmp_path_factory.mktemp("daemon"))
    yield d
    stop_daemon(d)


@pytest.fixture()
def client(daemon: Daemon) -> Iterator[Recoater]:
    """An operator's client of the session's daemon; the machine idle and
    homed, no print or sequence active, when the test starts."""
    c = daemon.client()
    c.stop()
    yield c
    c.close()


@pytest.fixture()
def viewer(daemon: Daemon) -> Iterator[Recoater]:
    """A viewer's client of the session's daemon."""
    c = daemon.client("viewer")
    yield c
    c.close()


#: A short pass: 20 mm at 100 mm/s, a 50 µm layer.
SHORT = {"velocity_mm_s": 100.0, "layer_um": 50.0, "travel_mm": 20.0}

#: A guided weight calibration like the thesis's, small: three positions,
#: both axes, two weights each (18 readings of 200 samples); the Rust tests'
#: own.
WEIGHT_SEQUENCE = (REPO / "tests" / "fixtures" / "weight-sequence.toml").read_text()
