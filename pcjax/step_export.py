"""The one-device training step, traced once and kept on disk (`jax.export`), so that a second run skips tracing.

JAX's persistent compilation cache (pcjax.platform) skips XLA's compile, but its key is computed from the lowered
program, so every start still traces and lowers the step: 2.6-5.0 s for ResNet-50 at 224 px (benchmarks/README.md).
`ExportedStep` traces it the first time, serialises the lowered program with `jax.export` into
`$XDG_CACHE_HOME/pcjax/steps/` (else ~/.cache/pcjax/steps; PCJAX_COMPILATION_CACHE=0 turns this off with the
compilation cache), and later starts deserialise it instead, lower the small wrapper around it (0.3-0.4 s for the
demo) and compile it: a compilation-cache hit from the second start on, in which XLA loads the cached executable
(0.8-1.0 s for the demo). `load_in_background` does the last part on a thread, so that train.py reads its data
meanwhile (benchmarks/README.md, "Loading the step while the data is read").

The file's name is a digest of everything that shapes the program: pcjax's source (every .py and .cc file of the
package), the jax and jaxlib versions, XLA_FLAGS, which dtypes run on oneDNN and whether the CPU has AVX-512 (both
pick convolution paths: nn.conv_impl), the step's static options, and the
shapes, dtypes and tree structure of its inputs. The step is the pmapped one's function (train_step.train_step with
axis AXIS) vmapped over a device axis of 1, so its collectives are those of one pmap device; several local devices
keep the pmapped step (jax.export does not take pmap). Needs the `flatbuffers` package (a pcjax dependency).
"""

import functools
import hashlib
import importlib.metadata
import json
import os
import threading
from importlib import resources

import jax

from pcjax import onednn, platform
from pcjax.files import atomic_write_bytes

FORMAT = "pcjax-exported-step-v1"
_ONEDNN_TARGETS = [f"pcjax_onednn_conv_{kind}" for kind in ("forward", "backward_data", "backward_weights")]


def cache_folder(environ=None, name: str = "steps") -> str | None:
    """Where exported steps ("steps") or other results kept between starts (training.random_model: "init") live, or
    None when the compilation cache is turned off (PCJAX_COMPILATION_CACHE=0)."""
    environ = os.environ if environ is None else environ
    if platform.compilation_cache_off(environ):
        return None
    return os.path.join(os.path.dirname(platform.default_cache_dir(environ)), name)


@functools.cache
def source_digest() -> str:
    """sha256 of pcjax's source files (.py and .cc, by relative path), read once per process."""
    digest = hashlib.sha256()
    root = resources.files("pcjax")
    stack = [root]
    files = []
    while stack:
        folder = stack.pop()
        for entry in folder.iterdir():
            if entry.is_dir():
                stack.append(entry)
            elif entry.name.endswith((".py", ".cc")):
                files.append(entry)
    for entry in sorted(files, key=str):
        digest.update(os.path.relpath(str(entry), str(root)).encode())
        digest.update(entry.read_bytes())
    return digest.hexdigest()


def cache_key(parts: dict) -> str:
    """The 32-hex digest naming something kept between starts (an exported step, training.random_model's initial
    weights): `parts` (JSON values) and what shapes all of them, pcjax's source, the jax and jaxlib versions and the
    backend."""
    common = {
        "source": source_digest(),
        "jax": jax.__version__,
        "jaxlib": importlib.metadata.version("jaxlib"),
        "backend": jax.default_backend(),
    }
    return hashlib.sha256(json.dumps({**common, **parts}, sort_keys=True).encode()).hexdigest()[:32]


def step_key(static: tuple, leaves, treedef) -> str:
    """The digest naming the exported program of a step with these static options and inputs."""
    cpu = jax.default_backend() == "cpu"
    return cache_key(
        {
            "format": FORMAT,
            "xla_flags": os.environ.get("XLA_FLAGS"),
            "onednn": list(onednn.status()["dtypes"]) if cpu else [],
            "avx512": onednn.avx512() if cpu else None,
            "static": repr(static),
            "tree": str(treedef),
            "inputs": [(tuple(x.shape), str(x.dtype)) for x in leaves],
        }
    )


def _avals(leaves) -> list:
    """jax.ShapeDtypeStruct of each leaf (array or ShapeDtypeStruct), keeping its sharding (None for numpy)."""
    return [jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None)) for x in leaves]


class ExportedStep:
    """step(params, state, opt_state, batch) -> (params, state, opt_state, metrics), inputs and outputs with a
    leading device axis of 1 (train_step.replicate / shard), params, state and opt_state donated: the program of
    `function` (a per-device step using collectives over `axis_name`), exported on first use or read from the cache.
    `static` names everything about `function` that its inputs do not (part of the file's name); `folder` None:
    export every time, keep nothing."""

    def __init__(self, function, axis_name: str, static: tuple, folder: str | None):
        self._vmapped = jax.vmap(function, axis_name=axis_name)
        self._static, self._folder = static, folder
        self._compiled = self._carry_treedef = self._metric_names = self._avals = self._treedef = None
        self._loading = None  # (thread, outcome) while load_in_background's compile runs
        self.source = None  # "exported" or "cache": how the program was obtained (after the first call)

    def __call__(self, params, state, opt_state, batch):
        carry = (params, state, opt_state)
        leaves, treedef = jax.tree.flatten((*carry, batch))
        if self._loading is not None and not self._finish_loading(leaves, treedef):
            self._compiled = None  # compiled for other inputs than these
        if self._compiled is None:
            avals, path = _avals(leaves), self._path(leaves, treedef)
            lowered = self._prepare(avals, treedef, len(jax.tree.leaves(carry)), jax.tree.structure(carry), path)
            self._compiled = lowered.compile()
        out = self._compiled(*leaves)
        n = len(out) - len(self._metric_names)
        return (*jax.tree.unflatten(self._carry_treedef, out[:n]), dict(zip(self._metric_names, out[n:], strict=True)))

    def load_in_background(self, carry: tuple, batch) -> bool:
        """Where the program for inputs like (carry, batch) is already in the cache folder: read and lower it now,
        then compile it on a thread (XLA loading its cached executable, 0.8-1.0 s for the demo, without Python's
        lock) while the caller goes on with its setup; the first call waits for it. carry (params, state,
        opt_state) and batch: arrays or jax.ShapeDtypeStruct with the first call's shapes, dtypes and shardings.
        Returns whether it started: not where nothing is cached (an export and a full compile would outlast any
        error the caller's setup may still raise)."""
        leaves, treedef = jax.tree.flatten((*carry, batch))
        path = self._path(leaves, treedef)
        if path is None or self._compiled is not None or self._loading is not None or not os.path.exists(path + ".bin"):
            return False
        lowered = self._prepare(_avals(leaves), treedef, len(jax.tree.leaves(carry)), jax.tree.structure(carry), path)
        outcome = {}

        def compile_program():
            try:
                outcome["compiled"] = lowered.compile()
            except BaseException as error:  # raised again by the first call
                outcome["error"] = error

        thread = threading.Thread(target=compile_program, name="pcjax-step-compile")
        thread.start()
        self._loading = (thread, outcome)
        return True

    def _finish_loading(self, leaves, treedef) -> bool:
        """Wait for load_in_background's compile (raising its error); whether it was for inputs like these (their
        tree, shapes and dtypes)."""
        thread, outcome = self._loading
        thread.join()
        self._loading = None
        if "error" in outcome:
            raise outcome["error"]
        self._compiled = outcome["compiled"]
        return treedef == self._treedef and [(x.shape, x.dtype) for x in leaves] == [
            (a.shape, a.dtype) for a in self._avals
        ]

    def _path(self, leaves, treedef) -> str | None:
        """The cache file (without .bin / .json) of the program for these inputs, None without a cache folder."""
        if self._folder is None:
            return None
        return os.path.join(self._folder, f"step-{step_key(self._static, leaves, treedef)}")

    def _prepare(self, avals, treedef, num_carry: int, carry_treedef, path: str | None):
        """The program for these inputs (jax.stages.Lowered), read from their cache file `path` (`_path`), else
        exported (and kept there; None: kept nowhere)."""
        exported, names = self._read(path) if path else (None, None)
        if exported is None:
            exported, names = self._export(avals, treedef, num_carry)
            if path:
                self._write(path, exported, names)
            self.source = "exported"
        else:
            self.source = "cache"
        self._carry_treedef, self._metric_names = carry_treedef, names
        self._avals, self._treedef = avals, treedef
        return jax.jit(exported.call, donate_argnums=tuple(range(num_carry))).lower(*avals)

    def _export(self, avals, treedef, num_carry: int):
        names = []

        def flat(*leaves):
            *carry, metrics = self._vmapped(*jax.tree.unflatten(treedef, leaves))
            names[:] = sorted(metrics)
            return [*jax.tree.leaves(carry), *(metrics[k] for k in names)]

        checks = [jax.export.DisabledSafetyCheck.custom_call(target) for target in _ONEDNN_TARGETS]
        step = jax.jit(flat, donate_argnums=tuple(range(num_carry)))
        return jax.export.export(step, disabled_checks=checks)(*avals), list(names)

    @staticmethod
    def _read(path: str):
        """(Exported, metric names) from `path` (.bin + .json), or (None, None) when absent or unreadable (a
        damaged or foreign file is exported again and overwritten, never trusted)."""
        try:
            with open(path + ".json", encoding="utf-8") as f:
                meta = json.load(f)
            with open(path + ".bin", "rb") as f:
                blob = f.read()
            if meta.get("format") != FORMAT or hashlib.sha256(blob).hexdigest() != meta.get("sha256"):
                return None, None
            return jax.export.deserialize(bytearray(blob)), list(meta["metrics"])
        except (OSError, ValueError, KeyError, TypeError):
            return None, None

    @staticmethod
    def _write(path: str, exported, names) -> None:
        blob = bytes(exported.serialize())
        try:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            atomic_write_bytes(path + ".bin", blob)
            meta = {"format": FORMAT, "sha256": hashlib.sha256(blob).hexdigest(), "metrics": names}
            atomic_write_bytes(path + ".json", json.dumps(meta).encode())
        except OSError:  # a read-only cache folder costs the next start its trace, nothing else
            pass
