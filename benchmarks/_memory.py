"""Peak memory of dask worker processes, for the benchmarks that run a `distributed.LocalCluster`.

Why not ``client.run(lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)``: dask starts its worker
processes with multiprocessing's "spawn" (fork + exec), and on Linux a process's ``ru_maxrss`` survives exec: a
spawned worker reports at least the peak RSS of the process that spawned it (checked: a child spawned by a
426 MB parent reports ru_maxrss 426 MB and VmHWM 28 MB). The LocalCluster's nannies live in the benchmark
process, so every worker would report the benchmark's own peak. ``VmHWM`` in ``/proc/PID/status`` is the
high-water mark of the process's own address space (reset at exec), kept by the kernel, so nothing between two
reads is missed.

The pipeline and the simulator create their LocalCluster inside `scheduling.compute` (no client is handed back),
so `WorkerPeaks` samples instead: a thread lists the descendants of this process every `interval` seconds and reads
VmHWM of those that are multiprocessing-spawned children (the dask workers; multiprocessing's resource tracker
is excluded). VmHWM only grows, so a worker's figure can miss only what it allocated in its last `interval`
seconds, after its last task (while shutting down).
"""

from __future__ import annotations

import resource
import threading
from pathlib import Path

import psutil


def vm_hwm_mb(pid: int | str = "self") -> float | None:
    """Peak resident set (VmHWM) of a process in MiB, or None where /proc is not readable (not Linux, exited)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def self_peak_mb() -> float:
    """Peak RSS of this process in MiB (VmHWM; ru_maxrss where /proc is missing)."""
    hwm = vm_hwm_mb()
    return hwm if hwm is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _is_worker(proc: psutil.Process) -> bool:
    cmd = " ".join(proc.cmdline())
    return "spawn_main" in cmd or "forkserver" in cmd


class WorkerPeaks:
    """Context manager: per worker process started while inside, its peak RSS (VmHWM, MiB).

    ``peaks`` maps pid to MiB after exit; `summary()` gives the JSON record.
    """

    def __init__(self, interval: float = 0.2):
        self.interval = interval
        self.peaks: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="worker-peaks", daemon=True)
        self._me = psutil.Process()
        self._before: set[int] = set()

    def _sample(self) -> None:
        try:
            children = self._me.children(recursive=True)
        except psutil.Error:
            return
        for proc in children:
            if proc.pid in self._before:
                continue
            try:
                if proc.pid not in self.peaks and not _is_worker(proc):
                    continue
            except psutil.Error:
                continue
            mb = vm_hwm_mb(proc.pid)
            if mb is not None:
                self.peaks[proc.pid] = max(mb, self.peaks.get(proc.pid, 0.0))

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            self._sample()

    def __enter__(self) -> WorkerPeaks:
        self._before = {p.pid for p in self._me.children(recursive=True)}
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def summary(self) -> dict:
        """{"method", "workers", "peak_rss_mb" (one per worker process, sorted), "max_mb"}."""
        vals = sorted(self.peaks.values())
        return {
            "method": f"VmHWM of each spawned worker process, sampled every {self.interval} s",
            "workers": len(vals),
            "peak_rss_mb": [round(v, 1) for v in vals],
            "max_mb": round(max(vals), 1) if vals else None,
        }
