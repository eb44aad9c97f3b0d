"""Shared benchmark plumbing: machine description, timing with proper synchronisation, peak memory,
running one case in a fresh subprocess, tables."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from acfnet.markdown import markdown_table


def machine_info(device: str = "cpu") -> dict[str, Any]:
    """What the numbers were measured on."""
    info: dict[str, Any] = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "device": device,
    }
    if device.startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
        info["cuda"] = torch.version.cuda
    return info


def cpu_model() -> str:
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def synchronize(device: str) -> None:
    """Wait for the work queued on CUDA ``device`` (``cuda`` / ``cuda:N``); nothing on the CPU."""
    if device.startswith("cuda"):
        torch.cuda.synchronize(device)


def time_fn(fn: Callable[[], object], device: str, repeat: int, warmup: int = 1) -> dict[str, Any]:
    """Wall time of ``fn`` in seconds over ``repeat`` runs after ``warmup`` untimed ones, synchronising CUDA
    around every call: ``median_s``, ``min_s``, ``times_s`` (every run) and ``repeat``."""
    for _ in range(warmup):
        fn()
    synchronize(device)
    times = []
    for _ in range(repeat):
        synchronize(device)
        t0 = time.perf_counter()
        fn()
        synchronize(device)
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "times_s": times, "repeat": repeat}


def max_rss_bytes() -> int:
    """This process's resident-set high-water mark (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def time_and_peak(fn: Callable[[], object], device: str, repeat: int, warmup: int = 1, *,
                  over_allocated: bool = False) -> tuple[dict[str, Any], int]:
    """:func:`time_fn` of ``fn`` and the peak memory in bytes while it ran: on CUDA ``max_memory_allocated``
    after ``reset_peak_memory_stats`` (less what was allocated before, with ``over_allocated``), on the CPU the
    growth of :func:`max_rss_bytes` (the peak extra memory over what exists when called)."""
    cuda = device.startswith("cuda")
    if cuda:
        torch.cuda.reset_peak_memory_stats(device)
    base = (torch.cuda.memory_allocated(device) if over_allocated else 0) if cuda else max_rss_bytes()
    timing = time_fn(fn, device, repeat, warmup)
    return timing, (torch.cuda.max_memory_allocated(device) if cuda else max_rss_bytes()) - base


def run_case_subprocess(target: str, case: dict[str, Any], timeout: float | None = None) -> dict[str, Any]:
    """Run ``function(case)`` of ``target`` = ``"package.module:function"`` in a fresh Python process and return
    its result (a JSON-serialisable dict), so that the case's peak memory and lazy initialisation are its own.

    The result travels through a temporary JSON file (output the case prints cannot corrupt it). A case that
    fails or runs past ``timeout`` seconds gives ``{**case, "error": ..., "stderr_tail": [...]}``.
    """
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "result.json"
        code = (f"import json, pkgutil; case = json.loads({json.dumps(json.dumps(case))}); "
                f"open({str(out)!r}, 'w').write(json.dumps(pkgutil.resolve_name({target!r})(case)))")
        try:
            done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout,
                                  check=False)
        except subprocess.TimeoutExpired:
            return {**case, "error": f"timed out after {timeout} s", "stderr_tail": []}
        if done.returncode != 0 or not out.is_file():
            lines = done.stderr.strip().splitlines() or ["(no output)"]
            return {**case, "error": f"subprocess failed (rc {done.returncode}): {lines[-1]}",
                    "stderr_tail": lines[-12:]}
        return json.loads(out.read_text())


def format_table(rows: Sequence[dict[str, Any]], columns: Sequence[tuple[str, str]]) -> str:
    """A Markdown table of ``rows`` with ``columns`` = (key, header)."""
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
        return "" if v is None else str(v)

    return markdown_table([h for _, h in columns], [[fmt(r.get(k)) for k, _ in columns] for r in rows])
