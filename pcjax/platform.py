"""What the machine is, and the process-wide settings pcjax makes before JAX starts its backend.

`configure()` runs once, from `import pcjax`, and only touches what the user left unset:

- XLA_FLAGS. On a CPU-only JAX (no GPU/TPU plugin installed, or JAX_PLATFORMS=cpu) with a jaxlib known to take it,
  pcjax sets `--xla_cpu_experimental_ynn_fusion_type=-individual_convolution` (the subtractive form: convolutions
  go to XLA's own Eigen kernels instead of YNNPACK, every other YNNPACK fusion stays as the default has it), which
  is faster for ResNet training and inference on the CPUs measured (benchmarks/README.md). Any XLA_FLAGS value the
  user set, even an empty one, is left exactly as it is, and so `XLA_FLAGS= python ...` opts out. The flag only
  acts when it is set before JAX initialises its backend, so it is set from `import pcjax`; when the backend is
  already running (jax used before pcjax was imported) nothing is changed and `settings()` says so.
- The persistent compilation cache. On by default in `$XDG_CACHE_HOME/pcjax/jax` (else `~/.cache/pcjax/jax`), so
  that a second run of the same training step loads its compiled code instead of compiling it again.
  PCJAX_COMPILATION_CACHE=DIR picks another folder, PCJAX_COMPILATION_CACHE=0 (or off) turns it off, and a
  JAX_COMPILATION_CACHE_DIR (or a jax_compilation_cache_dir set in jax.config) of the user's own wins.

Nothing here imports jax unless jax is already imported; `cpu_info()` reads /proc/cpuinfo.
"""

import importlib.metadata
import importlib.util
import os
import sys

YNN_CONV_FLAG = "--xla_cpu_experimental_ynn_fusion_type=-individual_convolution"
# jaxlib versions on which the flag was checked to exist (an unknown flag in XLA_FLAGS aborts the process)
YNN_FLAG_MIN_JAXLIB = (0, 10)
CACHE_ENV = "PCJAX_COMPILATION_CACHE"
_OFF = ("0", "off", "false", "no", "none")

_settings: dict = {}


def cpu_info() -> dict:
    """{"model": CPU model name, "cores": logical CPUs, "flags": sorted instruction-set flags of interest} (Linux:
    /proc/cpuinfo; elsewhere the model from the platform module and no flags)."""
    model, flags = None, set()
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name":
                    model = value.strip()
                elif key == "flags" and not flags:
                    flags = set(value.split())
    except OSError:
        pass
    if model is None:  # platform.processor() runs `uname -p` in a subprocess: only where /proc/cpuinfo has no model
        import platform as _platform

        model = _platform.processor() or _platform.machine()
    interesting = ("avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512dq", "avx512_bf16", "avx512_fp16",
                   "avx512_vnni", "amx_bf16", "amx_tile")  # fmt: skip
    return {"model": model, "cores": os.cpu_count() or 1, "flags": [f for f in interesting if f in flags]}


def _version(dist: str):
    try:
        text = importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None
    parts = []
    for piece in text.split(".")[:3]:
        digits = "".join(ch for ch in piece if ch.isdigit())
        parts.append(int(digits or 0))
    return tuple(parts)


def _accelerator_plugin_installed() -> bool:
    """True when a JAX plugin (CUDA, ROCm, ...) or libtpu is installed: the default backend is then likely not the
    CPU, and its own copy of XLA may not know CPU flags."""
    if importlib.util.find_spec("jax_plugins") is not None:
        return True
    if importlib.util.find_spec("libtpu") is not None:
        return True
    try:
        return bool(importlib.metadata.entry_points(group="jax_plugins"))
    except Exception:  # a broken distribution's metadata must not stop `import pcjax`
        return False


def _backend_started() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return xla_bridge.backends_are_initialized()
    except Exception:  # private API moved: assume the worst (too late to set flags)
        return True


def cpu_only_jax(environ=None) -> bool:
    """Whether JAX will run on the CPU: JAX_PLATFORMS names only cpu, or no accelerator plugin is installed."""
    environ = os.environ if environ is None else environ
    platforms = environ.get("JAX_PLATFORMS", "").strip().lower()
    if platforms:
        return [p.strip() for p in platforms.split(",") if p.strip()] == ["cpu"]
    return not _accelerator_plugin_installed()


def configure_xla_flags(environ=None) -> str:
    """Set XLA_FLAGS to YNN_CONV_FLAG when the user has not set XLA_FLAGS and JAX will run on the CPU. Returns what
    happened: "set", "user XLA_FLAGS", "backend already initialised", "not a CPU-only JAX", "jaxlib too old"."""
    environ = os.environ if environ is None else environ
    if "XLA_FLAGS" in environ:
        return "user XLA_FLAGS"
    if _backend_started():
        return "backend already initialised"
    if not cpu_only_jax(environ):
        return "not a CPU-only JAX"
    jaxlib = _version("jaxlib")
    if jaxlib is None or jaxlib[:2] < YNN_FLAG_MIN_JAXLIB:
        return "jaxlib too old"
    environ["XLA_FLAGS"] = YNN_CONV_FLAG
    return "set"


def default_cache_dir(environ=None) -> str:
    environ = os.environ if environ is None else environ
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "pcjax", "jax")


def compilation_cache_off(environ=None) -> bool:
    """Whether PCJAX_COMPILATION_CACHE turns pcjax's caches off (0, off, ..., or empty)."""
    environ = os.environ if environ is None else environ
    choice = environ.get(CACHE_ENV)
    return choice is not None and choice.strip().lower() in (*_OFF, "")


def configure_compilation_cache(environ=None) -> str:
    """Point JAX's persistent compilation cache at pcjax's folder unless the user chose one or turned it off.
    Returns "off", "user: DIR" or the folder used."""
    environ = os.environ if environ is None else environ
    if compilation_cache_off(environ):
        return "off"
    choice = environ.get(CACHE_ENV)
    if environ.get("JAX_COMPILATION_CACHE_DIR"):
        return f"user: {environ['JAX_COMPILATION_CACHE_DIR']}"
    path = os.path.expanduser(choice) if choice else default_cache_dir(environ)
    if "jax" in sys.modules:  # jax read its environment already: set the option itself, unless the user did
        import jax

        if jax.config.jax_compilation_cache_dir:
            return f"user: {jax.config.jax_compilation_cache_dir}"
        jax.config.update("jax_compilation_cache_dir", path)
    else:
        environ["JAX_COMPILATION_CACHE_DIR"] = path
    return path


def configure() -> dict:
    """Both settings above, once per process; returns `settings()`."""
    if not _settings:
        _settings["xla_flags"] = configure_xla_flags()
        _settings["compilation_cache"] = configure_compilation_cache()
    return settings()


# ---------------------------------------------------------------------------------------------- the allocator

ALLOCATOR_ENV = "PCJAX_ALLOCATOR"
_PRELOADED_ENV = "PCJAX_ALLOCATOR_PRELOADED"  # set on the re-executed process: never re-execute twice
# name -> (library files, in order of preference; environment it needs). tcmalloc: no report of allocations over
# 1 GiB on stderr (ResNet-50 steps make them). jemalloc: freed pages are never returned to the system (with its
# default decay it faults every step's buffers in again, as glibc does).
ALLOCATORS = {
    "tcmalloc": (
        ("libtcmalloc_minimal.so.4", "libtcmalloc.so.4"),
        {"TCMALLOC_LARGE_ALLOC_REPORT_THRESHOLD": "1" + "0" * 15},
    ),
    "jemalloc": (("libjemalloc.so.2",), {"MALLOC_CONF": "dirty_decay_ms:-1,muzzy_decay_ms:-1"}),
}
LIBRARY_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib", "/usr/local/lib")


def allocator_library(name: str, dirs=LIBRARY_DIRS) -> str | None:
    """The path of allocator `name`'s shared library (ALLOCATORS) in the system's library folders, else None."""
    for filename in ALLOCATORS[name][0]:
        for folder in dirs:
            path = os.path.join(folder, filename)
            if os.path.isfile(path):
                return path
    return None


def allocator_environment(name: str, environ=None, dirs=LIBRARY_DIRS) -> dict | None:
    """The environment that preloads allocator `name` (LD_PRELOAD and the allocator's settings, any of the user's
    own kept), or None when its library is not installed."""
    environ = os.environ if environ is None else environ
    path = allocator_library(name, dirs)
    if path is None:
        return None
    return {**ALLOCATORS[name][1], **environ, "LD_PRELOAD": path}


def preload_allocator(environ=None, execve=os.execve, dirs=LIBRARY_DIRS) -> str:
    """For pcjax's command lines, called first thing: run the command again under tcmalloc (else jemalloc), which
    keep freed memory mapped. XLA's CPU runtime frees every step's buffers and glibc hands them back to the
    system, so each training step faults them all in again: 1-1.4 s of kernel time per ResNet-50 B = 8 step,
    6-7 s after PyTorch steps (benchmarks/README.md, "The allocator"). Returns why it did not (when it did, the
    process is replaced and nothing returns).

    PCJAX_ALLOCATOR: "auto" (the default: tcmalloc, else jemalloc, else the system's), "tcmalloc", "jemalloc", or
    "system" (never). Only where it is safe: Linux, a CPU-only JAX, not started yet (jax not imported), and no
    LD_PRELOAD of the user's; a named allocator that is not installed is an error."""
    environ = os.environ if environ is None else environ
    choice = environ.get(ALLOCATOR_ENV, "auto").strip().lower() or "auto"
    if choice not in ("auto", "system", *ALLOCATORS):
        raise ValueError(f"{ALLOCATOR_ENV}={environ[ALLOCATOR_ENV]!r}: expected auto, system, {', '.join(ALLOCATORS)}")
    if environ.get(_PRELOADED_ENV):
        return f"preloaded {environ[_PRELOADED_ENV]}"
    if choice == "system":
        return f"{ALLOCATOR_ENV}=system"
    if environ.get("LD_PRELOAD"):
        return "user LD_PRELOAD"
    if not sys.platform.startswith("linux") or "jax" in sys.modules or not cpu_only_jax(environ):
        return "not a fresh CPU-only process on Linux"
    for name in (choice,) if choice in ALLOCATORS else tuple(ALLOCATORS):
        env = allocator_environment(name, environ, dirs)
        if env is not None:
            for key in _set_by_configure(environ):  # the new process's `import pcjax` sets them again, and says so
                env.pop(key, None)
            execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], {**env, _PRELOADED_ENV: name})
            return f"re-executed with {name}"  # only reached when execve is not the real one (tests)
    if choice in ALLOCATORS:
        raise ValueError(f"{ALLOCATOR_ENV}={choice}: {ALLOCATORS[choice][0][0]} not found in {', '.join(dirs)}")
    return "no tcmalloc or jemalloc installed"


def _set_by_configure(environ) -> list[str]:
    """The environment variables this process's configure() set (not the user's)."""
    keys = ["XLA_FLAGS"] if _settings.get("xla_flags") == "set" else []
    if _settings.get("compilation_cache") == environ.get("JAX_COMPILATION_CACHE_DIR"):
        keys.append("JAX_COMPILATION_CACHE_DIR")
    return keys


def allocator() -> str:
    """The allocator this process runs with: "tcmalloc" or "jemalloc" (preloaded by pcjax), "LD_PRELOAD=..." (the
    user's), else "system"."""
    if os.environ.get(_PRELOADED_ENV):
        return os.environ[_PRELOADED_ENV]
    return f"LD_PRELOAD={os.environ['LD_PRELOAD']}" if os.environ.get("LD_PRELOAD") else "system"


def settings() -> dict:
    """What configure() did: {"xla_flags": status, "compilation_cache": folder or status}, plus the XLA_FLAGS and
    the CPU the process runs with."""
    return {**_settings, "XLA_FLAGS": os.environ.get("XLA_FLAGS"), "allocator": allocator(), "cpu": cpu_info()}


def process_age_s(stat_path: str = "/proc/self/stat", uptime_path: str = "/proc/uptime") -> float | None:
    """Seconds since this process was created (its fork: an exec, such as preload_allocator's, keeps the clock
    running), from Linux's /proc at its 10 ms resolution; None where /proc does not tell."""
    try:
        with open(stat_path) as f:
            fields = f.read().rsplit(")", 1)[1].split()  # the command name, in parentheses, may hold spaces
        with open(uptime_path) as f:
            uptime_s = float(f.read().split()[0])
        return max(uptime_s - int(fields[19]) / os.sysconf("SC_CLK_TCK"), 0.0)  # field 22, starttime, in ticks
    except (OSError, ValueError, IndexError):
        return None
