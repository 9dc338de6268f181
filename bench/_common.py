"""Helpers shared by the benchmark scripts."""

import resource


def vm_hwm_mb() -> float:
    """Peak resident memory of this process in MB (VmHWM; getrusage's ru_maxrss is inherited across fork/exec on
    Linux, so a subprocess started by a large parent would report the parent's peak)."""
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
