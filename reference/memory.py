"""The one resident-memory reader of the benchmarks (Linux /proc, MiB)."""

import resource


def rss_mib(*, peak: bool = False) -> float:
    """Resident set size of this process in MiB: now (VmRSS), or its peak (VmHWM) with peak=True.

    The peak is VmHWM, not ru_maxrss, which Linux carries over from the parent across fork + exec (a process started
    from a big benchmark process would report the parent's peak); ru_maxrss only where /proc has no VmHWM."""
    field = "VmHWM" if peak else "VmRSS"
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024  # kB
    except OSError:
        pass
    if peak:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    return float("nan")
