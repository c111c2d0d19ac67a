"""pcjax.platform.preload_allocator: when pcjax's command lines start again under tcmalloc or jemalloc, with what
environment, and when they do not (the user's LD_PRELOAD or PCJAX_ALLOCATOR=system, a process that already runs
jax, a re-executed one). The decisions are checked with a recording execve on a folder of stand-in libraries; the
real re-execution in a fresh interpreter where Debian's libraries are installed."""

import os
import subprocess
import sys

import jax  # noqa: F401 (this process runs jax, as a test session does; `fresh` hides it)
import pytest

from pcjax import platform
from tests.support.cli_runs import REPO


class Recorder:
    def __init__(self):
        self.calls = []

    def __call__(self, path, argv, env):
        self.calls.append((path, argv, env))


@pytest.fixture
def fresh(monkeypatch):
    """This process as a command line before its first jax import sees it (jax itself stays loaded)."""
    monkeypatch.delitem(sys.modules, "jax")


def libraries(tmp_path, *names):
    for name in names:
        (tmp_path / name).write_bytes(b"stand-in")
    return (str(tmp_path),)


CPU = {"JAX_PLATFORMS": "cpu"}


def test_auto_prefers_tcmalloc_and_keeps_the_command_and_the_users_settings(tmp_path, fresh):
    dirs, execve = libraries(tmp_path, "libtcmalloc_minimal.so.4", "libjemalloc.so.2"), Recorder()
    environ = {**CPU, "MALLOC_CONF": "mine", "TCMALLOC_LARGE_ALLOC_REPORT_THRESHOLD": "5"}
    assert platform.preload_allocator(environ, execve, dirs) == "re-executed with tcmalloc"
    ((path, argv, env),) = execve.calls
    assert path == sys.executable and argv == [sys.executable, *sys.orig_argv[1:]]
    assert env["LD_PRELOAD"] == str(tmp_path / "libtcmalloc_minimal.so.4")
    assert env["PCJAX_ALLOCATOR_PRELOADED"] == "tcmalloc"
    assert env["MALLOC_CONF"] == "mine" and env["TCMALLOC_LARGE_ALLOC_REPORT_THRESHOLD"] == "5"


def test_jemalloc_when_it_is_the_one_installed_gets_no_decay(tmp_path, fresh):
    dirs, execve = libraries(tmp_path, "libjemalloc.so.2"), Recorder()
    assert platform.preload_allocator(dict(CPU), execve, dirs) == "re-executed with jemalloc"
    env = execve.calls[0][2]
    assert (
        env["LD_PRELOAD"].endswith("libjemalloc.so.2") and env["MALLOC_CONF"] == "dirty_decay_ms:-1,muzzy_decay_ms:-1"
    )
    execve = Recorder()
    both = libraries(tmp_path, "libtcmalloc_minimal.so.4")
    assert (
        platform.preload_allocator({**CPU, "PCJAX_ALLOCATOR": "jemalloc"}, execve, both) == "re-executed with jemalloc"
    )


@pytest.mark.parametrize(
    ("environ", "why"),
    [
        ({"PCJAX_ALLOCATOR": "system"}, "PCJAX_ALLOCATOR=system"),
        ({"LD_PRELOAD": "/opt/mine.so"}, "user LD_PRELOAD"),
        ({"PCJAX_ALLOCATOR_PRELOADED": "tcmalloc", "LD_PRELOAD": "/x.so"}, "preloaded tcmalloc"),
        ({"JAX_PLATFORMS": "cuda"}, "not a fresh CPU-only process on Linux"),
    ],
)
def test_the_users_choice_an_accelerator_or_a_second_start_leave_the_process_alone(tmp_path, fresh, environ, why):
    dirs, execve = libraries(tmp_path, "libtcmalloc_minimal.so.4"), Recorder()
    assert platform.preload_allocator({**CPU, **environ}, execve, dirs) == why
    assert execve.calls == []


def test_a_process_that_runs_jax_already_is_left_alone(tmp_path):
    dirs, execve = libraries(tmp_path, "libtcmalloc_minimal.so.4"), Recorder()
    assert "jax" in sys.modules
    assert platform.preload_allocator(dict(CPU), execve, dirs) == "not a fresh CPU-only process on Linux"
    assert execve.calls == []


def test_nothing_installed_is_fine_unless_an_allocator_was_named(tmp_path, fresh):
    execve = Recorder()
    assert platform.preload_allocator(dict(CPU), execve, (str(tmp_path),)) == "no tcmalloc or jemalloc installed"
    with pytest.raises(ValueError, match=r"PCJAX_ALLOCATOR=tcmalloc: libtcmalloc_minimal.so.4 not found in "):
        platform.preload_allocator({**CPU, "PCJAX_ALLOCATOR": "tcmalloc"}, execve, (str(tmp_path),))
    with pytest.raises(ValueError, match="PCJAX_ALLOCATOR='glibc': expected auto, system, tcmalloc, jemalloc"):
        platform.preload_allocator({**CPU, "PCJAX_ALLOCATOR": "glibc"}, execve, (str(tmp_path),))
    assert execve.calls == []


INSTALLED = [name for name in platform.ALLOCATORS if platform.allocator_library(name)]
REPORT = """
import os, sys
from pcjax import platform
print("started", flush=True)
platform.preload_allocator()
maps = open("/proc/self/maps").read()
import jax
print(platform.settings()["allocator"], platform.settings()["xla_flags"], any(
    os.path.realpath(os.environ["LD_PRELOAD"]) in line for line in maps.splitlines()))
"""


@pytest.mark.skipif(not INSTALLED, reason="neither Debian's libtcmalloc-minimal4 nor libjemalloc2 is installed")
def test_a_fresh_interpreter_starts_again_under_the_allocator_once():
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PCJAX_ALLOCATOR", "LD_PRELOAD", "XLA_FLAGS"))}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, "-c", REPORT], capture_output=True, text=True, cwd=REPO, env=env)
    assert done.returncode == 0, done.stderr
    # the first start prints "started" and is replaced; the second prints it again, then its allocator
    assert done.stdout.split() == ["started", "started", INSTALLED[0], "set", "True"], done.stdout


def test_process_age_reads_the_start_tick_after_a_command_name_with_spaces_and_parentheses(tmp_path):
    ticks = os.sysconf("SC_CLK_TCK")
    fields = ["S", *["0"] * 18, str(50 * ticks)]  # field 3 (state) to field 22 (starttime): started at 50 s uptime
    (tmp_path / "stat").write_text("4242 (my (odd) name) " + " ".join(fields) + " 0 0\n")
    (tmp_path / "uptime").write_text("62.50 100.00\n")
    age = platform.process_age_s(str(tmp_path / "stat"), str(tmp_path / "uptime"))
    assert age == pytest.approx(12.5)
    assert platform.process_age_s(str(tmp_path / "missing"), str(tmp_path / "uptime")) is None
    (tmp_path / "stat").write_text("4242 (truncated")
    assert platform.process_age_s(str(tmp_path / "stat"), str(tmp_path / "uptime")) is None


@pytest.mark.skipif(not os.path.isfile("/proc/self/stat"), reason="Linux /proc only")
def test_process_age_of_this_process_and_of_a_new_one():
    own = platform.process_age_s()
    code = "import time; from pcjax import platform; time.sleep(0.3); print(platform.process_age_s())"
    fresh = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert 0.3 <= fresh < 30 and own > fresh  # this test process started before the one it spawned
