"""What machine a benchmark ran on: CPU model, cores, load, library versions, JAX device."""

from __future__ import annotations

import datetime
import importlib.metadata
import os
import platform
import sys

PACKAGES = ("jax", "jaxlib", "casadi", "brax", "numpy", "flax", "optax")


def cpu_model() -> str:
    """The ``model name`` line of /proc/cpuinfo (or the platform's processor string)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages, or None where the platform has none."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def describe() -> dict:
    """``{"cpu", "cores", "cores_usable", "memory_gb", "python", "jax", "casadi", "versions", "device",
    "platform", "date_utc", "load_average_start"}``."""
    import jax

    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    try:
        memory_gb = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        memory_gb = None
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", "") or ""
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "memory_gb": memory_gb,
        "python": sys.version.split()[0],
        "jax": versions["jax"],
        "casadi": versions["casadi"],
        "versions": versions,
        "device": dev.platform if kind in ("", dev.platform) else f"{dev.platform}: {kind}",
        "device_count": jax.device_count(),
        "platform": platform.platform(),
        "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "load_average_start": load_average(),
    }
