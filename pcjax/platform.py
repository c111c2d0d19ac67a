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
    import platform as _platform

    model, flags = _platform.processor() or _platform.machine(), set()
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
    interesting = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_fp16", "avx512_vnni", "amx_bf16", "amx_tile")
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


def configure_compilation_cache(environ=None) -> str:
    """Point JAX's persistent compilation cache at pcjax's folder unless the user chose one or turned it off.
    Returns "off", "user: DIR" or the folder used."""
    environ = os.environ if environ is None else environ
    choice = environ.get(CACHE_ENV)
    if choice is not None and choice.strip().lower() in (*_OFF, ""):
        return "off"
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


def settings() -> dict:
    """What configure() did: {"xla_flags": status, "compilation_cache": folder or status}, plus the XLA_FLAGS and
    the CPU the process runs with."""
    return {**_settings, "XLA_FLAGS": os.environ.get("XLA_FLAGS"), "cpu": cpu_info()}
