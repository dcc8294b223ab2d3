"""What the command line prints on stderr: the product's own progress and messages, and nothing of its libraries'
internals unless asked for (`-v`).

`configure(verbose)` is the first thing the command line does (before MediaPipe, TensorFlow Lite, dask or zarr are
imported). By default it

- sets the native loggers' environment variables (`NATIVE_ENV`: glog's ``GLOG_minloglevel``, TensorFlow's
  ``TF_CPP_MIN_LOG_LEVEL``, gRPC's ``GRPC_VERBOSITY``) before any native library loads, so that they and the
  worker processes started later (which inherit the environment) log errors only;
- filters what native code writes to the process's stderr (file descriptor 2), `quiet_native_logs`: MediaPipe
  0.10.14 logs through Abseil, which has no environment variable and is never initialised ("WARNING: All log
  messages before absl::InitializeLog() is called are written to STDERR", then "W0000 ... inference_feedback_manager.cc:114]
  Feedback manager requires a model with a single signature ..." per model and camera), and TensorFlow Lite's
  "INFO: Created TensorFlow Lite XNNPACK delegate for CPU." ignores the variables too. The descriptor is replaced
  by a pipe; a thread forwards every line except those of `NATIVE_LINES` (glog / Abseil INFO and WARNING lines,
  TensorFlow Lite's INFO lines, Abseil's pre-initialisation notice), and except warnings that worker processes
  (which never run `configure`) print for third-party files. Native ERROR and FATAL lines are kept;
- routes Python warnings through `logging` (`logging.captureWarnings`) and shows those raised by the product's own
  code (`PACKAGE_DIR`), as records of the logger "totalcapture.warnings" ("CATEGORY: message (FILE:LINE)");
  third-party warnings (protobuf's deprecations, ...) are shown with `-v` only;
- shows the product's own log records (loggers `totalcapture.*`) from WARNING up and third-party records from ERROR
  up, except asyncio's "Task was destroyed but it is pending!" / "Task exception was never retrieved" and
  zarr's internals, which only follow an error the product has already handled and reported (a corrupt chunk).

`configure(verbose=True)` restores everything: DEBUG logging of every logger, the native loggers' own settings (the
variables this module set are removed), no filter on stderr, every warning.

The filter is only installed where Python's stderr is the process's own (`sys.stderr is sys.__stderr__`): a host
that captured it (pytest, an embedding application) keeps what it set up.
"""

from __future__ import annotations

import atexit
import logging
import os
import re
import sys
import threading
import warnings
from pathlib import Path

NATIVE_ENV = {"GLOG_minloglevel": "2", "TF_CPP_MIN_LOG_LEVEL": "2", "GRPC_VERBOSITY": "ERROR"}
"""Environment variables of the native loggers (glog, TensorFlow / TensorFlow Lite, gRPC): errors only. A value the
user set is kept."""

NATIVE_LINES = re.compile(
    rb"^(?:[IW]\d{4} [\d:.]+ +\d+ [^ \]]+:\d+\] "  # glog / Abseil INFO and WARNING lines
    rb"|INFO: "  # TensorFlow Lite's minimal logging
    rb"|WARNING: All log messages before absl::InitializeLog\(\) is called are written to STDERR"
    rb"|WARNING: Logging before flag parsing goes to stderr\.)"  # absl-py before its flags are parsed
)
"""Lines of native (and absl-py) loggers that the default stderr filter drops."""

_WARNING_LINE = re.compile(rb"^(?P<path>/[^:]+\.py):\d+: \w*Warning: ")
"""A warning printed by Python's default `warnings.showwarning` (a worker process's, which never ran `configure`):
'PATH:LINE: CATEGORY: message', followed by the source line indented by two spaces."""

_FORMATTED_WARNING = re.compile(r"^(?P<path>.+?):(?P<line>\d+): (?P<message>\w+: .*?)\n(?:  .*\n?)?$", re.S)
"""`warnings.formatwarning`'s text: 'PATH:LINE: CATEGORY: message' and the source line indented by two spaces."""

PACKAGE_DIR = Path(__file__).resolve().parents[1]
"""The `totalcapture` package's folder: warnings raised in files under it (outside any site-packages) are the
product's own."""

FORMAT = "%(levelname)s %(name)s: %(message)s"
QUIET_RECORDS = (
    ("asyncio", re.compile(r"Task was destroyed but it is pending|Task exception was never retrieved")),
    ("zarr", None),
)
"""(logger, message pattern or None for every record): records shown with `-v` only. asyncio's lines follow a
zarr read that failed (a corrupt chunk: the reader reports it with the stage, frame and array) while its sibling
reads were still pending; zarr's own logger only describes such internals."""

VERBOSE_ENV = "TOTALCAPTURE_VERBOSE"
"""Set to 1 by `configure(verbose=True)` (0 otherwise): processes started later (dask workers) inherit it, so that
`quiet_native_logs` there leaves `-v`'s output alone."""

_state: dict = {"verbose": None, "env_set": [], "filter": None}


def product_file(path: str | bytes) -> bool:
    """Whether a source file is the product's own (under `PACKAGE_DIR`, not in a site-packages folder)."""
    p = os.fsdecode(path)
    return p.startswith(str(PACKAGE_DIR) + os.sep) and "site-packages" not in p and "dist-packages" not in p


class _ProductRecords(logging.Filter):
    """The default console filter: the product's records from the handler's level up, third-party ones from ERROR
    up, Python warnings only when raised by product code, none of `QUIET_RECORDS`."""

    def filter(self, record: logging.LogRecord) -> bool:
        name = record.name
        if name == "py.warnings":
            text = str(record.args[0]) if record.args else str(record.msg)
            m = _FORMATTED_WARNING.match(text)
            if m is None or not product_file(m["path"]):
                return False
            rel = os.path.relpath(m["path"], PACKAGE_DIR)
            record.name, record.msg, record.args = "totalcapture.warnings", f"{m['message']} ({rel}:{m['line']})", ()
            return True
        for logger, pattern in QUIET_RECORDS:
            if name == logger or name.startswith(logger + "."):
                if pattern is None or pattern.search(record.getMessage()):
                    return False
        return name == "totalcapture" or name.startswith("totalcapture.") or record.levelno >= logging.ERROR


def configure(verbose: bool = False) -> None:
    """Set up the console for the command line (module docstring); call it before the heavy imports. Calling it
    again (with the other `verbose`) switches."""
    _state["verbose"] = bool(verbose)
    os.environ[VERBOSE_ENV] = "1" if verbose else "0"
    root = logging.getLogger()
    for h in [h for h in root.handlers if getattr(h, "_totalcapture", False)]:
        root.removeHandler(h)
    handler = logging.StreamHandler()  # sys.stderr at the time of each record (see `_CurrentStderr`)
    handler.stream = _CurrentStderr()
    handler.setFormatter(logging.Formatter(FORMAT))
    handler._totalcapture = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbose else logging.WARNING)
    logging.captureWarnings(True)
    if verbose:
        warnings.simplefilter("default")  # every warning once per location, deprecations included
        _restore_env()
        restore_native_logs()
        return
    handler.addFilter(_ProductRecords())
    logging.getLogger("absl").setLevel(logging.ERROR)  # absl-py's Python logger (imported by MediaPipe)
    quiet_native_logs()


class _CurrentStderr:
    """A stream that writes to whatever `sys.stderr` is when a record is emitted (a host may swap it)."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()


def quiet_native_logs() -> None:
    """Set `NATIVE_ENV` (before a native library loads) and install the stderr filter of `NATIVE_LINES`, unless
    `configure(verbose=True)` was called. Idempotent; the detector calls it before importing MediaPipe, so that a
    process that did not go through the command line (a dask worker, a library user) is quiet too."""
    if _state["verbose"] or (_state["verbose"] is None and os.environ.get(VERBOSE_ENV) == "1"):
        return
    for name, value in NATIVE_ENV.items():
        if name not in os.environ:
            os.environ[name] = value
            _state["env_set"].append(name)
    if _state["filter"] is None and sys.stderr is sys.__stderr__ and sys.__stderr__ is not None:
        try:
            _state["filter"] = _StderrFilter()
        except OSError:  # no usable descriptor 2 (a daemon): nothing to filter
            _state["filter"] = None


def restore_native_logs() -> None:
    """Remove the stderr filter (descriptor 2 is the process's stderr again); what was in flight is forwarded."""
    f = _state["filter"]
    _state["filter"] = None
    if f is not None:
        f.close()


def _restore_env() -> None:
    for name in _state["env_set"]:
        if os.environ.get(name) == NATIVE_ENV.get(name):
            del os.environ[name]
    _state["env_set"] = []


def hidden_lines() -> int:
    """How many lines the stderr filter dropped so far (0 without one)."""
    f = _state["filter"]
    return 0 if f is None else f.dropped


class _StderrFilter:
    """Descriptor 2 replaced by a pipe whose reader thread forwards to the original stderr every line but the
    native loggers' (`NATIVE_LINES`) and third-party warnings printed by other processes. Partial lines (progress
    bars redraw with carriage returns) are forwarded as they come unless they may start a dropped line."""

    def __init__(self):
        sys.stderr.flush()
        self.original = os.dup(2)
        read, write = os.pipe()
        os.dup2(write, 2)
        os.close(write)
        self.read = read
        self.dropped = 0
        self._closed = False
        self._skip_source_line = False
        self._thread = threading.Thread(target=self._pump, name="totalcapture-stderr-filter", daemon=True)
        self._thread.start()
        atexit.register(self.close)

    def _keep(self, line: bytes) -> bool:
        if self._skip_source_line:
            self._skip_source_line = False
            if line.startswith(b"  "):
                self.dropped += 1
                return False
        if NATIVE_LINES.match(line):
            self.dropped += 1
            return False
        m = _WARNING_LINE.match(line)
        if m and not product_file(m.group("path")):
            self.dropped += 1
            self._skip_source_line = True
            return False
        return True

    def _may_start_dropped(self, fragment: bytes) -> bool:
        """Whether an unfinished line could still become one that is dropped (then it waits for its end)."""
        if self._skip_source_line:
            return True
        return bool(re.match(rb"^(?:[IW]\d|INFO|WARN|/)", fragment)) or fragment in (b"I", b"W")

    def _pump(self) -> None:
        pending = b""
        while True:
            try:
                chunk = os.read(self.read, 1 << 16)
            except OSError:
                break
            if not chunk:
                break
            pending += chunk
            *lines, pending = pending.split(b"\n")
            out = [line + b"\n" for line in lines if self._keep(line)]
            if pending and not self._may_start_dropped(pending):
                out.append(pending)
                pending = b""
            if out:
                self._write(b"".join(out))
        if pending and self._keep(pending):
            self._write(pending)
        os.close(self.read)

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.original, view)
            except OSError:
                return
            view = view[n:]

    def close(self) -> None:
        """Descriptor 2 back to the original stderr; the reader forwards what is left and stops (it waits at most
        a second: child processes may still hold the pipe)."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        os.dup2(self.original, 2)
        self._thread.join(timeout=1.0)
        if not self._thread.is_alive():
            os.close(self.original)
