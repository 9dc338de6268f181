"""Process-wide settings softjax needs, applied only when asked: :func:`configure`."""

from __future__ import annotations

import os
import re

import jax

from .errors import SoftjaxError

__all__ = ["configure"]

_FLAG = re.compile(r"--xla_force_host_platform_device_count=(\d+)")


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def configure(host_devices: int | None = None) -> int:
    """Set up JAX's CPU devices for sharded snapshot jobs; call it before JAX's first computation.

    ``host_devices=N`` asks for N CPU devices (``jax_num_cpu_devices``); without it the count already requested in
    the environment (``XLA_FLAGS=--xla_force_host_platform_device_count=N``) is used. When N >= the usable cores,
    XLA:CPU's worker pool is enlarged to N + 1 (``PJRT_NPROC``, unless set): host callbacks of all devices at once
    would otherwise deadlock. Returns N. An error if JAX has already started with other settings.

    softjax changes no other JAX setting, except float64 (``jax_enable_x64``), which ``import softjax`` turns on, and
    ``JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS``, which it defaults to true when it is imported before JAX.
    """
    if host_devices is None:
        m = _FLAG.search(os.environ.get("XLA_FLAGS", ""))
        n = int(m.group(1)) if m else 1
    else:
        n = int(host_devices)
        if n < 1:
            raise SoftjaxError(f"host_devices must be >= 1, got {host_devices}")
    if n > 1 and n >= _usable_cores() and not (os.environ.get("PJRT_NPROC") or os.environ.get("NPROC")):
        os.environ["PJRT_NPROC"] = str(n + 1)  # read by XLA:CPU when its client starts
    if host_devices is not None:
        try:
            jax.config.update("jax_num_cpu_devices", n)
        except RuntimeError:
            have = len(jax.devices("cpu"))
            if have != n:
                raise SoftjaxError(
                    f"softjax.configure(host_devices={n}) came after JAX started (it runs {have} CPU device(s)): call "
                    f"it before any JAX computation, or start with XLA_FLAGS=--xla_force_host_platform_device_count={n}"
                    f" PJRT_NPROC={n + 1}") from None
    return n
