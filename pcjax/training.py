"""The training run: setup, epochs, validation, checkpoints, the final report. `train.py` is a thin command line over
`prepare_run_folder(...)` and `train(config, log)`.

A run is a `TrainConfig` (pcjax.config) and a `RunLog`. Writes under the run folder: train.log, metrics.jsonl (one
JSON object per step and per epoch), checkpoints/step-…/ (every epoch and every `save_every` steps; the newest two
are kept), weights.safetensors, curves.png and the final evaluation (eval.json, eval.png).

What goes wrong, and what then (docs/failures.md): bad rows are refused at setup (or left out, counted, with
skip_bad); a non-finite loss, gradient or parameter stops the run at the step (NonFiniteLoss) with the last good
checkpoint kept; SIGTERM / SIGINT during the steps finish the current step, checkpoint it and raise Interrupted;
the epoch checkpoint is written before validation, so a failed validation loses no training.
"""

import contextlib
import dataclasses
import functools
import hashlib
import math
import os
import shutil
import signal
import threading
import time
from dataclasses import dataclass, fields

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from pcjax import checkpoint, datasets, evaluation, model, onednn, platform, report, step_export
from pcjax import train_step as ts
from pcjax.cli import check_outputs_apart as apart
from pcjax.config import TrainConfig, flag_of
from pcjax.data import loader
from pcjax.data import table as tables
from pcjax.files import LOCK_FILE, atomic_write_json
from pcjax.metrics import format_table
from pcjax.pose import pose_views
from pcjax.pretrain.weights import load_init  # a pcjax weights file, or a torch checkpoint (MoCo) through convert/
from pcjax.runlog import Progress, RunLog, format_duration, read_jsonl

# What a run writes into its folder (and --overwrite deletes): files, the checkpoints folder, evaluate.py's reports
RUN_OUTPUTS = ("train.log", "metrics.jsonl", "weights.safetensors", "curves.png", "eval.json", "eval.png")
RUN_FOLDERS = ("checkpoints",)
LOG_FILES = ("train.log", "metrics.jsonl")
EVAL_FOLDER_PREFIX = "eval-"
MULTI_PROCESS_STOP_EVERY = 10  # steps between the processes' agreement on a stop signal (a blocking collective)


class NonFiniteLoss(RuntimeError):
    """The loss or the gradient of a step, or the parameters after its update, were NaN or infinite."""


class Interrupted(BaseException):
    """SIGTERM or SIGINT stopped the run. A BaseException, like KeyboardInterrupt, so that no `except Exception`
    on the way turns it into another error. `exit_code`: 128 + the signal number (143 SIGTERM, 130 SIGINT)."""

    def __init__(self, signum: int, detail: str):
        super().__init__(f"{signal.Signals(signum).name}: {detail}")
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class StopSignals:
    """SIGTERM and SIGINT handlers for a run. Inside `deferring()` (the training steps) a first signal only sets
    `signum`: the loop stops after the current step, checkpointed. Elsewhere, or at a second signal, the handler
    raises Interrupted at once (outside the steps nothing is lost: the newest checkpoint holds the last step)."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.signum = None
        self._deferred = False

    def _handle(self, signum, frame):
        if self._deferred and self.signum is None:
            self.signum = signum
            return
        raise Interrupted(signum, "stopped")

    @contextlib.contextmanager
    def installed(self):
        """Handlers in place for the block (only in the main thread, the only one Python delivers signals to)."""
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        previous = {signum: signal.signal(signum, self._handle) for signum in self.SIGNALS}
        try:
            yield self
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)

    @contextlib.contextmanager
    def deferring(self):
        """A signal during the block waits: for the loop to stop at a step boundary, or (one not acted on) for the
        block to end, which then raises Interrupted."""
        self._deferred = True
        try:
            yield
        finally:
            self._deferred = False
        if self.signum is not None:
            raise Interrupted(self.signum, "stopped")


def prepare_run_folder(out: str, *, resume: bool, overwrite: bool) -> None:
    """Refuse a run folder that holds a run (`_run_entries`), unless resuming it; with `overwrite`, first delete
    what a run writes there (RUN_OUTPUTS, RUN_FOLDERS, evaluate.py's eval-* folders, temporary leftovers; other
    files stay). Raises ValueError naming the folder."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out} is not a folder")
    found = _run_entries(out)
    if not found or resume:
        return
    if not overwrite:
        shown = ", ".join(found[:4]) + (", …" if len(found) > 4 else "")
        raise ValueError(
            f"--out {out} is not empty ({shown}): --resume continues the run there, --overwrite replaces it"
        )
    for name in sorted(os.listdir(out)):
        path = os.path.join(out, name)
        if os.path.isdir(path) and (name in RUN_FOLDERS or name.startswith((EVAL_FOLDER_PREFIX, ".tmp-"))):
            shutil.rmtree(path)
        elif name in RUN_OUTPUTS or name.startswith(".tmp-"):
            os.unlink(path)


def check_outputs_apart(config: TrainConfig, *, overwrite: bool = False) -> None:
    """ValueError before any work when something the run writes (or --overwrite deletes) under its folder is one
    of its inputs, the table or the --init weights, symlinks resolved (pcjax.cli.check_outputs_apart)."""
    out = config.run_folder
    try:
        table = datasets.resolve(config.dataset, config.data_root)[1]
    except ValueError:  # an unknown dataset: reported by setup, with the others
        table = None
    outputs = [os.path.join(out, name) for name in RUN_OUTPUTS]
    outputs += [os.path.join(out, name) + os.sep for name in RUN_FOLDERS]
    if overwrite and os.path.isdir(out):
        outputs += [os.path.join(out, n) + os.sep for n in os.listdir(out) if n.startswith(EVAL_FOLDER_PREFIX)]
    apart([("output", path) for path in outputs], [("--dataset", table), ("--init", config.init)])


def _run_entries(out: str) -> list:
    """What in `out` makes it a run folder not to write over: everything but the two log files and the lock, and
    the metrics log too once it holds a step (so a run that failed before its first step can be fixed and started
    again)."""
    entries = sorted(os.listdir(out)) if os.path.isdir(out) else []
    found = [name for name in entries if name not in (*LOG_FILES, LOCK_FILE)]
    if "metrics.jsonl" in entries:
        try:
            logged = read_jsonl(os.path.join(out, "metrics.jsonl"), warn=lambda message: None)  # --resume reports it
            stepped = any(r.get("kind") == "step" for r in logged)
        except ValueError:
            stepped = True
        found += ["metrics.jsonl"] if stepped else []
    return found


# -------------------------------------------------------------------------------------------------- setup


def ensure_rendered(entry, table_path: str, root: str, images: int, log: RunLog) -> None:
    """Render a built-in dataset (`entry.render`) into `root` when its table is absent (every process may try; one
    wins)."""
    if os.path.isfile(table_path):
        return
    log.info(f"building the {entry.name} dataset: {images} images into {root}")
    start = time.perf_counter()
    try:
        progress = Progress(images, label="rendering", enabled=log.enabled)
        datasets.renderer_of(entry)(root, images=images, progress=progress)
    except FileExistsError:
        if not os.path.isfile(table_path):
            raise
    log.info(f"  done in {time.perf_counter() - start:.0f} s")


INIT_FILES_KEPT = 8  # random_model's files (ResNet-18: 45 MB, ResNet-50: 94 MB); the least recently used go first


def random_model(arch: str, key, folder: str | None):
    """model.init(key, arch) as one compiled program (not a few hundred eagerly dispatched ops: seconds on CPU), kept
    in `folder` as a weights file named by a digest of the arch, the key, pcjax's source, the jax and jaxlib versions
    and the backend. A later start reads that file (ResNet-18: 0.05 s) instead of loading the compiled init from the
    compilation cache (0.5 s on the 2-core AVX2 EPYC: benchmarks/README.md); the values are the same bits. An
    unreadable file is computed and written again; folder None: computed every time, nothing kept. The folder keeps
    the INIT_FILES_KEPT most recently used files."""
    if folder is None:
        return jax.jit(model.init, static_argnums=1)(key, arch)
    key_data = [str(jax.random.key_impl(key)), np.asarray(jax.random.key_data(key)).tolist()]
    digest = step_export.cache_key({"arch": arch, "key": key_data})
    path = os.path.join(folder, f"init-{arch}-{digest}.safetensors")
    with contextlib.suppress(OSError, ValueError):
        params, state = model.load(path)
        os.utime(path)  # used now: the last to be pruned
        return params, state
    params, state = jax.jit(model.init, static_argnums=1)(key, arch)
    with contextlib.suppress(OSError):  # a read-only cache folder costs later starts the compiled init, nothing else
        os.makedirs(folder, exist_ok=True)
        model.save(path, params, state)
        _prune_initial_models(folder, INIT_FILES_KEPT)
    return params, state


def _prune_initial_models(folder: str, keep: int) -> None:
    """Remove all but the `keep` most recently used initial-model files of `folder` (random_model)."""
    names = [name for name in os.listdir(folder) if name.startswith("init-") and name.endswith(".safetensors")]
    paths = sorted((os.path.join(folder, name) for name in names), key=os.path.getmtime, reverse=True)
    for stale in paths[keep:]:
        with contextlib.suppress(OSError):
            os.remove(stale)


def initial_model(config: TrainConfig, key, log: RunLog):
    """Random (params, state) for config.arch, with the parts of the config.init weights file put in (checked)."""
    loaded_params, loaded_state = load_init(config.init) if config.init else ({}, {})
    if "encoder" in loaded_params:
        arch = model.encoder_arch(loaded_params["encoder"])
        if arch != config.arch:
            raise ValueError(f"--init {config.init} holds a {arch} encoder but --arch is {config.arch}")
    params, state = random_model(config.arch, key, step_export.cache_folder(name="init"))
    if not config.init:
        return params, state
    for name in loaded_params:
        for have, want, what in ((loaded_params, params, "params"), (loaded_state, state, "state")):
            if name not in want:
                raise ValueError(f"--init {config.init}: unexpected part {name!r} (expected encoder and/or head)")
            source = f"--init {config.init} ({what}.{name})"
            model.check_tree(model.flatten(have.get(name, {})), model.flatten(want[name]), source, exact_dtype=False)
        params[name] = jax.tree.map(jnp.asarray, loaded_params[name])
        state[name] = jax.tree.map(jnp.asarray, loaded_state.get(name, {}))
    log.info(f"initialised {', '.join(sorted(loaded_params))} from {config.init}; the rest at random")
    return params, state


@dataclass(frozen=True)
class Setup:
    """What a run fixes at setup and never changes: options, data, schedule, devices, the compiled step, and the
    run's reporting handles (log, progress bar, stop signals)."""

    config: TrainConfig
    log: RunLog
    dataset: datasets.Dataset
    table_path: str
    root: str
    train_rows: dict
    val_groups: dict  # {group name: rows}, reported separately at the end
    val_rows: dict  # all validation rows, for the per-epoch figure
    class_order: tuple  # per-class tables in this order (the paper's)
    per_epoch: int
    total_steps: int
    decay_step: int
    devices: list
    process_index: int
    process_count: int
    p_step: object
    rng_data: list
    paper: dict  # the paper's figures beside the final report ({} when the dataset has none)
    left_out: dict  # {"train" | "validation": {reason: rows}} left out at setup by skip_bad
    data: dict  # data_fingerprint of the rows, recorded in every checkpoint
    stop: StopSignals
    progress: Progress
    start_time: float

    @property
    def out(self) -> str:
        return self.config.run_folder

    @property
    def is_main(self) -> bool:
        return self.process_index == 0


@dataclass(frozen=True)
class State:
    """What a step or an epoch changes: each takes a State and returns a new one."""

    step: int
    replicated: tuple  # (params, state, opt_state), one copy per local device
    last_saved: str | None = None  # the newest checkpoint folder
    rate: float = math.nan  # training images/s
    replaced: int = 0  # training samples whose image failed to decode, replaced (skip_bad)
    bad_paths: frozenset = frozenset()  # those images

    def host_model(self):
        """(params, state) of the first local device, as numpy."""
        return ts.unreplicate(self.replicated[:2])


def _read_rows(config: TrainConfig, log: RunLog):
    """The dataset's rows: (entry, table path, image root, training rows, validation groups, all validation rows,
    class order, {part: {reason: rows left out}}). Images and boxes are checked (see `_usable`)."""
    entry, table_path, root = datasets.resolve(config.dataset, config.data_root)
    if entry.render is not None:
        ensure_rendered(entry, table_path, root, config.synthetic_images, log)
    table = tables.read_table(table_path, root=root)
    if repeated := tables.duplicate_rows(table):
        log.info(f"warning: {table_path}: {repeated} rows repeat an earlier row exactly (each is trained on as often)")
    unusable = {reason: n for reason, n in tables.select_with_counts(table, split="all")[1].items() if n}
    if unusable:
        counts = ", ".join(f"{reason} {n}" for reason, n in unusable.items())
        log.info(f"{table_path}: rows left out of training and evaluation (nothing to learn from): {counts}")
    left_out = {}
    train_rows = datasets.training_rows(entry, table, shot=config.shot, seed=config.seed)
    train_rows, left_out["train"] = _usable(train_rows, "training", config, root, table_path, log)
    groups = entry.eval_groups(table)
    if config.eval:
        if not sum(tables.num_rows(rows) for rows in groups.values()):
            raise ValueError(
                f"{table_path}: no validation rows ({entry.name}: {', '.join(groups)}); --no-eval trains without"
            )
        checked = {
            name: _usable(rows, f"{name} validation", config, root, table_path, log) for name, rows in groups.items()
        }
        groups = {name: rows for name, (rows, _) in checked.items()}
        left_out["validation"] = {
            reason: sum(counts[reason] for _, counts in checked.values()) for reason in tables.IMAGE_REASONS
        }
    return (
        entry,
        table_path,
        root,
        train_rows,
        groups,
        tables.concat(groups.values()),
        datasets.class_order(entry, table),
        left_out,
    )


def _usable(rows, what: str, config: TrainConfig, root: str, table_path: str, log: RunLog):
    """(rows, {reason: rows left out}): rows whose image reads and whose box lies inside it (tables.check_images).
    A bad row is a ValueError naming it (and counting the others) unless config.skip_bad: then it is left out and
    counted in the log."""
    check = tables.check_images(rows, root, table_path)
    if not check.problems:
        return rows, check.counts
    counts = ", ".join(f"{reason.replace('_', ' ')} {n}" for reason, n in check.counts.items() if n)
    if not config.skip_bad:
        others = len(check.problems) - 1
        more = f" (and {others} more {what} rows: {counts} in all)" if others else ""
        raise ValueError(f"{check.problems[0]}{more}; --skip-bad leaves such rows out")
    log.info(f"--skip-bad: left out {len(check.problems)} {what} rows ({counts}); the first: {check.problems[0]}")
    return tables.rows_take(rows, check.usable), check.counts


def setup(
    config: TrainConfig, log: RunLog, stop: StopSignals, resume: bool = False, resume_anyway: bool = False
) -> tuple:
    """Read the data, build the model and the compiled step, or (resume) continue the newest checkpoint of the
    run folder: its options (`check_resumable`) and data (`check_same_data`; resume_anyway: a difference is
    logged, not refused) must be the run's. Returns (Setup, State at the starting step)."""
    process_index, process_count = jax.process_index(), jax.process_count()
    devices = jax.local_devices()
    b = loader.local_batch(config.bs, process_count, len(devices))
    key = jax.random.key(config.seed)
    exported = None
    if len(devices) == 1 and process_count == 1:  # a program jax.export can keep, so later starts skip the trace
        exported = ts.exported_recipe_step(
            lr_feat=config.lr_feat, config=config.step_config(), folder=step_export.cache_folder()
        )
        exported.load_in_background(  # a cached program loads while the model and data are read (pcjax.step_export)
            ts.recipe_carry_shapes(*model.template(config.arch), lr_feat=config.lr_feat, devices=devices),
            ts.device_batch_shapes(b, config.image_size, pose_views(flip=config.flip, rot=config.rot), len(devices)),
        )
    params, state = initial_model(config, key, log)

    entry, table_path, root, train_rows, val_groups, val_rows, order, left_out = _read_rows(config, log)
    data = data_fingerprint(train_rows, val_rows, root)
    paper = evaluation.read_paper_tables() if config.eval else {}
    per_epoch = loader.steps_per_epoch(tables.num_rows(train_rows), config.bs)
    if per_epoch == 0:
        raise ValueError(
            f"{table_path}: {tables.num_rows(train_rows)} training rows, fewer than one batch of {config.bs}"
        )
    total_steps = config.epochs * per_epoch if config.steps is None else min(config.steps, config.epochs * per_epoch)
    decay_step = ts.decay_step_of(config.lr_step, per_epoch)
    optimizer, p_step = ts.recipe_step(
        lr=config.lr, lr_feat=config.lr_feat, decay_step=decay_step, config=config.step_config()
    )
    p_step = exported or p_step
    opt_state = ts.initial_opt_state(optimizer, params)

    step, last_saved = 0, checkpoint.latest(config.run_folder) if resume else None
    if resume and last_saved is None:
        log.info(f"--resume: no checkpoint under {checkpoint.checkpoint_dir(config.run_folder)} yet, starting afresh")
        log.truncate_after(0)
    elif resume:
        meta = checkpoint.read_meta(last_saved)  # options first: a changed --arch is named, not a key mismatch
        check_resumable(meta, config, per_epoch, last_saved)
        for note in check_same_data(meta, data, last_saved, anyway=resume_anyway):
            log.info(f"note: {note}")
        params, state, opt_state, meta = checkpoint.load(last_saved, opt_state, like=(params, state))
        step = int(meta["step"])
        log.truncate_after(step)
        log.info(f"resumed {last_saved}: step {step} (epoch {step // per_epoch + 1}, batch {step % per_epoch})")

    log.info(
        f"{entry.name} {table_path}: {tables.num_rows(train_rows)} training rows, "
        + ", ".join(f"{tables.num_rows(rows)} {name}" for name, rows in val_groups.items())
        + " validation rows"
    )
    log.info(
        f"{config.arch} at {config.image_size} px, batch {config.bs} over {process_count} process(es) x "
        f"{len(devices)} {devices[0].platform} device(s), {per_epoch} steps/epoch, {total_steps} steps, lr "
        f"{config.lr} / encoder {config.lr_feat} (÷10 from step {decay_step if decay_step != ts.NEVER else 'never'}), "
        f"PoseNCE κ={config.pose_nce} τ={config.tau} {config.step_config().weighting}, {config.precision}"
    )
    log.record({"kind": "config", "step": step, **config.as_dict()})
    setup_done_s = platform.process_age_s()
    progress = Progress(
        total_steps * config.bs, label="training", every_s=config.log_every, skip_first=True,
        enabled=process_index == 0,
    )  # fmt: skip
    fixed = Setup(
        config=config,
        log=log,
        dataset=entry,
        table_path=table_path,
        root=root,
        train_rows=train_rows,
        val_groups=val_groups,
        val_rows=val_rows,
        class_order=order,
        per_epoch=per_epoch,
        total_steps=total_steps,
        decay_step=decay_step,
        devices=devices,
        process_index=process_index,
        process_count=process_count,
        p_step=announcing_first_call(p_step, lambda: log_start(log, setup_done_s)),
        rng_data=jax.random.key_data(key).tolist(),
        paper=paper,
        left_out=left_out,
        data=data,
        stop=stop,
        progress=progress,
        start_time=time.perf_counter(),
    )
    return fixed, State(step=step, replicated=ts.replicate((params, state, opt_state), devices), last_saved=last_saved)


def announcing_first_call(step, announce):
    """`step` that calls announce() once, when its first call returns: the first step dispatched (its program read
    or traced, loaded or compiled, and enqueued), which is where a start ends."""
    called = False

    def call(*args):
        nonlocal called
        out = step(*args)
        if not called:
            called = True
            announce()
        return out

    return call


def log_start(log: RunLog, setup_done_s: float | None) -> None:
    """Log and record how long the start took, in seconds since the process was created (platform.process_age_s):
    to the end of setup (imports, data tables, model) and to the first step dispatched."""
    first_step_s = platform.process_age_s()
    if first_step_s is None or setup_done_s is None:
        return
    setup_done_s, first_step_s = round(setup_done_s, 1), round(first_step_s, 1)  # /proc counts in 10 ms ticks
    log.info(f"first step dispatched {first_step_s} s after the process started (setup done at {setup_done_s} s)")
    log.record({"kind": "start", "setup_done_s": setup_done_s, "first_step_dispatched_s": first_step_s})


def check_resumable(meta: dict, config: TrainConfig, per_epoch: int, path: str) -> None:
    """ValueError naming every trajectory option that differs from the checkpoint's run."""
    saved = meta.get("config", {}) if isinstance(meta.get("config"), dict) else {}
    flags = {f.name: flag_of(f) for f in fields(TrainConfig)}
    differ = []
    for name, value in config.trajectory().items():
        before = saved.get(name)
        if _comparable(name, before) != _comparable(name, value):
            differ.append(f"{flags[name]}: {before!r} -> {value!r}")
    if meta.get("steps_per_epoch") != per_epoch:
        differ.append(f"steps per epoch: {meta.get('steps_per_epoch')} -> {per_epoch}")
    if differ:
        raise ValueError(f"cannot resume {path} with different settings: " + "; ".join(differ))


def data_fingerprint(train_rows, val_rows, root: str) -> dict:
    """What a run trains and validates on, JSON-ready, for `check_same_data`: the row counts, a digest of each table
    column over the training then the validation rows (rows and labels), a digest of the images (path and size of
    each image the rows use, in order) and the data root (shown, not compared: the same data may move)."""
    rows = tables.concat([train_rows, val_rows])

    def digest(values) -> str:
        if values.dtype.kind in "US":
            data = "\x1f".join(values.tolist()).encode("utf-8", errors="surrogatepass")
        else:
            data = np.ascontiguousarray(values, np.float64 if values.dtype.kind == "f" else np.int64).tobytes()
        return hashlib.sha256(data).hexdigest()[:16]

    images = hashlib.sha256()
    for im_path in dict.fromkeys(rows["im_path"].tolist()):
        full = os.path.join(root, im_path)
        images.update(f"{im_path}\x1f{os.path.getsize(full) if os.path.isfile(full) else -1}\n".encode())
    return {
        "train_rows": tables.num_rows(train_rows),
        "val_rows": tables.num_rows(val_rows),
        "columns": {name: digest(rows[name]) for name in tables.COLUMNS},
        "images": images.hexdigest()[:16],
        "root": os.path.realpath(root),
    }


def check_same_data(meta: dict, data: dict, path: str, *, anyway: bool = False) -> list:
    """Compare the data fingerprint a checkpoint recorded with this run's (`data_fingerprint`). A difference is a
    ValueError naming it ("cannot resume … with different data: values of azimuth; …"), or with `anyway` a note.
    Returns the notes to log (a checkpoint of an older pcjax records no fingerprint: nothing to compare)."""
    saved = meta.get("data")
    if not isinstance(saved, dict) or not isinstance(saved.get("columns"), dict):
        return [f"{path} records no data fingerprint (an older checkpoint): the data is not compared"]
    differ = []
    for key, label in (("train_rows", "training rows"), ("val_rows", "validation rows")):
        if saved.get(key) != data[key]:
            differ.append(f"{label}: {saved.get(key)} -> {data[key]}")
    columns = [name for name, value in data["columns"].items() if saved["columns"].get(name) != value]
    if columns:
        differ.append(f"values of {', '.join(columns)}")
    if saved.get("images") != data["images"]:
        differ.append("images (the paths or sizes of the files the rows use)")
    if not differ:
        return []
    where = (
        f" (the run's data root: {saved.get('root')}, now {data['root']})" if saved.get("root") != data["root"] else ""
    )
    message = f"{path} was trained on different data: {'; '.join(differ)}{where}"
    if anyway:
        return [f"--resume-anyway: {message}"]
    raise ValueError(f"cannot resume: {message}; --resume-anyway continues all the same")


def _comparable(name: str, value):
    """Paths compare resolved (a table given relative and absolute is the same table)."""
    if name in ("dataset", "init") and isinstance(value, str) and os.path.exists(value):
        return os.path.realpath(value)
    return value


# -------------------------------------------------------------------------------------------------- steps


def save(run: Setup, state: State) -> State:
    """Checkpoint the state (process 0; once per step) and return it with `last_saved` set."""
    if not run.is_main or (state.last_saved and state.last_saved.endswith(f"step-{state.step:09d}")):
        return state
    host_params, host_state, host_opt = ts.unreplicate(state.replicated)
    meta = {
        "step": state.step,
        "epoch": state.step // run.per_epoch,
        "step_in_epoch": state.step % run.per_epoch,
        "steps_per_epoch": run.per_epoch,
        "rng": run.rng_data,
        "config": run.config.as_dict(),
        "data": run.data,
    }
    path = checkpoint.save(run.out, params=host_params, state=host_state, opt_state=host_opt, meta=meta)
    return dataclasses.replace(state, last_saved=path)


@functools.cache
def _finite_check():
    """Pmapped (params, state) -> per-device bool: every float finite (the update of a finite gradient can still
    overflow, e.g. with a huge learning rate)."""

    def finite(tree):
        return jnp.stack(
            [jnp.isfinite(x).all() for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
        ).all()

    return jax.pmap(finite)


EPOCH_SUMS = ("loss", "loss_angle", "loss_nce", "acc30")  # step metrics averaged into the epoch record


@dataclass(frozen=True)
class Dispatched:
    """A step sent to the devices whose outputs are not read yet: its number (1-based), metrics and the
    `_finite_check` of the updated params and state."""

    step: int
    metrics: dict
    model_finite: object


def collect(run: Setup, state: State, sums: dict, done: Dispatched | None) -> tuple:
    """Wait for a dispatched step (None: nothing to do); check, report and log its metrics. Returns (state with
    the new images/s, `sums` with the step's EPOCH_SUMS metrics and one more "count")."""
    if done is None:
        return state, sums
    metrics = {k: float(v) for k, v in ts.unreplicate(done.metrics).items()}
    epoch_of, in_epoch = (done.step - 1) // run.per_epoch, (done.step - 1) % run.per_epoch + 1
    where = f"at step {done.step} (epoch {epoch_of + 1}, batch {in_epoch} of {run.per_epoch}); the step was discarded"
    last_good = f"Last good checkpoint: {state.last_saved or 'none'}"
    if metrics["finite"] != 1.0:
        raise NonFiniteLoss(
            f"non-finite loss ({metrics['loss']}) or gradient (norm {metrics['grad_norm']}) {where}. {last_good}"
        )
    if not bool(ts.unreplicate(done.model_finite)):
        raise NonFiniteLoss(
            f"non-finite parameters after the update {where} (is the learning rate too large?). {last_good}"
        )
    note = f"epoch {epoch_of + 1}/{run.config.epochs} | loss {metrics['loss']:.3f} acc30 {metrics['acc30']:.3f}"
    rate = run.progress.update(done.step * run.config.bs, note=note)
    lr_now = run.config.lr * (0.1 if done.step - 1 >= run.decay_step else 1.0)
    elapsed = round(time.perf_counter() - run.start_time, 3)
    record = {"kind": "step", "step": done.step, "epoch": epoch_of + 1, "lr": lr_now, "time_s": elapsed}
    run.log.record(record | {k: round(v, 6) for k, v in metrics.items() if k != "finite"})
    sums = {k: sums[k] + metrics[k] for k in EPOCH_SUMS} | {"count": sums["count"] + 1}
    return dataclasses.replace(state, rate=rate), sums


def stop_requested(run: Setup, step: int) -> bool:
    """Whether a signal asked the run to stop. With several processes: whether any process got one, asked every
    MULTI_PROCESS_STOP_EVERY steps and at epoch ends (all processes ask at the same steps and stop together; the
    first process's signal number is then set on every process's run.stop)."""
    if run.process_count == 1:
        return run.stop.signum is not None
    if step % MULTI_PROCESS_STOP_EVERY and step % run.per_epoch:
        return False
    signums = multihost_utils.process_allgather(np.int32(run.stop.signum or 0))
    run.stop.signum = run.stop.signum or int(np.max(signums)) or None
    return run.stop.signum is not None


def _settle(state: State, pending) -> None:
    """Wait for the steps already dispatched (the replicated state and the pending step's outputs), so that no
    device computation still runs while an error unwinds and Python shuts down (a crash at exit otherwise)."""
    with contextlib.suppress(Exception):  # a failed device computation must not hide the error being raised
        jax.block_until_ready((state.replicated, pending))


def train_epoch(run: Setup, state: State) -> tuple:
    """Steps from state.step to the end of its epoch (or to total_steps). Returns (state, {metric: sum over the
    epoch's steps, "count": steps}).

    A step's metrics are read one step late, so the host prepares batch n+1 while the devices run step n; they are
    read at once where a checkpoint, the epoch's end or a stop comes next. A signal (run.stop) stops the loop
    after the current step: it is checked, checkpointed and logged, then Interrupted is raised. Any error first
    waits for the dispatched steps (`_settle`).
    """
    config, epoch = run.config, state.step // run.per_epoch
    sums = dict.fromkeys(EPOCH_SUMS, 0.0) | {"count": 0}
    batches = loader.train_batches(
        run.train_rows,
        run.root,
        bs=config.bs,
        seed=config.seed,
        epoch=epoch,
        image_size=config.image_size,
        flip=config.flip,
        rot=config.rot,
        start_step=state.step - epoch * run.per_epoch,
        workers=config.workers,
        process_index=run.process_index,
        process_count=run.process_count,
        skip_bad=config.skip_bad,
    )
    pending = None
    try:
        with batches, run.stop.deferring():
            for batch in batches:
                device_batch = ts.device_batch(batch, len(run.devices))
                *replicated, metrics = run.p_step(*state.replicated, device_batch)
                state = dataclasses.replace(state, step=state.step + 1, replicated=tuple(replicated))
                dispatched = Dispatched(state.step, metrics, _finite_check()(state.replicated[:2]))
                state, sums = collect(run, state, sums, pending)  # the previous step's, one step late
                pending = dispatched
                saving = bool(config.save_every) and state.step % config.save_every == 0
                if saving or state.step >= run.total_steps or state.step % run.per_epoch == 0:
                    state, sums = collect(run, state, sums, pending)
                    pending = None
                if saving:
                    state = save(run, state)
                if stop_requested(run, state.step):  # after the waits above, so that a signal during them counts
                    state, sums = collect(run, state, sums, pending)
                    pending = None
                    state = save(run, state)
                    raise Interrupted(run.stop.signum, f"stopped after step {state.step} of {run.total_steps}")
                if state.step >= run.total_steps:
                    break
    except BaseException:
        _settle(state, pending)
        raise
    finally:
        state = with_replaced(run, state, batches.stats)
    return state, sums


def with_replaced(run: Setup, state: State, stats: dict) -> State:
    """The state with an epoch's loader stats (skip_bad: samples replaced, their images) added; the new images
    logged."""
    new_paths = set(stats["bad_paths"]) - state.bad_paths
    if new_paths:
        shown = ", ".join(sorted(new_paths)[:3]) + (", …" if len(new_paths) > 3 else "")
        run.log.info(f"--skip-bad: {len(new_paths)} training images failed to decode, their samples replaced: {shown}")
    return dataclasses.replace(
        state, replaced=state.replaced + stats["skipped"], bad_paths=state.bad_paths | frozenset(new_paths)
    )


def end_of_epoch(run: Setup, state: State, sums: dict) -> State:
    """After a whole epoch: checkpoint, then validate (process 0) and log the epoch record. The checkpoint comes
    first, so that a failed validation loses no training."""
    count = sums["count"]
    if state.step % run.per_epoch or not count:
        return state
    with run.stop.deferring():
        state = save(run, state)
    epoch = state.step // run.per_epoch
    entry = {"kind": "epoch", "step": state.step, "epoch": epoch, "images_per_s": state.rate}
    entry.update({f"train_{k}": sums[k] / count for k in EPOCH_SUMS})
    if run.config.skip_bad:
        entry["replaced_samples"] = state.replaced
    if run.is_main and run.config.eval:
        params, model_state = state.host_model()
        summary = evaluation.evaluate(
            params,
            model_state,
            run.val_rows,
            run.root,
            order=run.class_order,
            batch_size=run.config.eval_bs,
            image_size=run.config.image_size,
        )[0]
        groups = group_means(summary, run.val_groups)
        entry.update({"val_acc30": summary["mean"]["acc30"], "val_mederr": summary["mean"]["mederr"]})
        entry.update({"val_acc30_global": summary["global"]["acc30"]})
        entry.update(groups)
        run.log.info(
            f"epoch {epoch}: train loss {entry['train_loss']:.3f} acc30 {entry['train_acc30']:.3f} | "
            f"val acc30 {entry['val_acc30']:.3f} mederr {entry['val_mederr']:.1f}° (class means"
            + "".join(f", {k.removeprefix('val_acc30_')} {v:.3f}" for k, v in groups.items())
            + f") | {format_duration(time.perf_counter() - run.start_time)} elapsed"
        )
    run.log.record(entry)
    return state


def group_means(summary: dict, groups: dict) -> dict:
    """{"val_acc30_<group>": class-mean Acc30 of the group's classes} from a summary over all validation rows, for
    datasets with several groups (procedural: base, novel)."""
    if len(groups) < 2:
        return {}
    means = {}
    for name, rows in groups.items():
        present = set(rows["cls_name"].tolist())
        values = [row["acc30"] for cls, row in summary["classes"].items() if cls in present]
        if values:
            means[f"val_acc30_{name}"] = sum(values) / len(values)
    return means


# ------------------------------------------------------------------------------------------------- the end


def finish(run: Setup, state: State) -> None:
    """Last checkpoint, weights file, curves and (process 0, unless --no-eval) the final report."""
    with run.stop.deferring():
        state = save(run, state)
    run.log.info(f"training done: {state.step} steps in {format_duration(time.perf_counter() - run.start_time)}")
    if not run.is_main:
        return
    params, model_state = state.host_model()
    weights = os.path.join(run.out, "weights.safetensors")
    meta = {"image_size": str(run.config.image_size), "step": str(state.step), "dataset": run.config.dataset}
    model.save(weights, params, model_state, metadata=meta)
    run.log.info(f"wrote {weights}")
    report.plot_curves(run.log.metrics_path, os.path.join(run.out, "curves.png"))
    if run.config.eval:
        final_report(run, state, params, model_state)


def group_summary(evaluated: dict, chance_acc30: float, chance_mederr: float) -> str:
    """One line per validation group: its class-mean Acc30 / MedErr (degrees) beside the prior-only baseline's and
    chance's, as a markdown table."""
    lines = [
        "| group | classes | objects | Acc30 | MedErr | prior-only Acc30 / MedErr | chance Acc30 / MedErr |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, group in evaluated.items():
        mean, prior = group["summary"]["mean"], group["mean_pose_baseline"]["mean"]
        classes, objects = len(group["summary"]["classes"]), len(group["rows"]["cls_name"])
        lines.append(
            f"| {name} | {classes} | {objects} | {mean['acc30']:.3f} | {mean['mederr']:.1f}° | "
            f"{prior['acc30']:.3f} / {prior['mederr']:.1f}° | {chance_acc30:.4f} / {chance_mederr:.1f}° |"
        )
    return "\n".join(lines)


def final_report(run: Setup, state: State, params, model_state) -> None:
    """Per-class Acc30 / MedErr on each validation group (procedural: base and novel classes), chance and a
    prior-only baseline, the paper's figures where they exist; eval.json and eval.png in the run folder."""
    log, config = run.log, run.config
    chance = evaluation.uniform_chance_acc(30.0)
    chance_median = evaluation.uniform_chance_median_deg()
    result = {"chance_acc30_uniform": chance, "chance_mederr_uniform": chance_median, "groups": {}}
    summaries = {}
    evaluated = evaluation.evaluate_groups(
        params,
        model_state,
        run.val_groups,
        run.root,
        order=run.class_order,
        train_angles=tables.angles_of(run.train_rows),
        batch_size=config.eval_bs,
        image_size=config.image_size,
    )
    for name, group in evaluated.items():
        summary, prior, rows = group["summary"], group["mean_pose_baseline"], group["rows"]
        summaries[name] = summary
        result["groups"][name] = {"summary": summary, "mean_pose_baseline": prior}
        log.info(f"\n{name} classes ({tables.num_rows(rows)} objects):\n{format_table(summary)}")
        log.info(
            f"  prior-only baseline (always the training set's mean pose): acc30 {prior['mean']['acc30']:.3f}, "
            f"mederr {prior['mean']['mederr']:.1f}° (class means)"
        )
    log.info(
        f"chance: uniformly random rotations have acc30 = (θ - sin θ)/π at θ = 30° = {chance:.4f} "
        f"and mederr {chance_median:.1f}°"
    )
    log.info("\n" + group_summary(evaluated, chance, chance_median))
    if config.skip_bad:
        result["left_out"] = {**run.left_out, "train_samples_replaced": state.replaced}
        result["bad_images"] = sorted(state.bad_paths)
        log.info(f"--skip-bad: rows left out {run.left_out}, training samples replaced {state.replaced}")
    reference = evaluation.paper_rows(run.paper, run.dataset.paper_key)
    if reference and len(summaries) == 1:
        log.info(
            "\nside by side with the paper:\n" + evaluation.side_by_side(next(iter(summaries.values())), reference)
        )
    atomic_write_json(os.path.join(run.out, "eval.json"), result)
    report.bar_chart(os.path.join(run.out, "eval.png"), summaries, f"{config.dataset}: {config.arch}", reference)
    log.info(f"wrote {os.path.join(run.out, 'eval.json')} and eval.png")


def exit_status(work, log: RunLog, run_folder: str) -> int:
    """work() -> its exit status, with the failures of docs/failures.md turned into one logged line and a status:
    3 a non-finite loss, gradient or parameter (also a metrics.jsonl record); 1 bad input (ValueError, OSError,
    PCJAX_ONEDNN=1 where oneDNN cannot load); 130 / 143 SIGINT / SIGTERM, naming the newest checkpoint of
    `run_folder` to --resume from."""
    try:
        return work()
    except NonFiniteLoss as error:
        log.error(str(error))
        log.record({"kind": "error", "message": str(error)})
        return 3
    except (ValueError, OSError) as error:
        log.error(str(error) or repr(error))
        return 1
    except onednn.OneDNNUnavailable as error:
        log.error(f"{onednn.ENV_MODE}=1 requires oneDNN: {error}; {onednn.ENV_MODE}=auto uses XLA's convolutions")
        return 1
    except (Interrupted, KeyboardInterrupt) as stop:  # KeyboardInterrupt: before the handlers are in place
        newest = checkpoint.latest(run_folder) or "none yet"
        log.error(f"{str(stop) or 'SIGINT: stopped'}; newest checkpoint {newest}; continue with --resume")
        return stop.exit_code if isinstance(stop, Interrupted) else 130


def train(config: TrainConfig, log: RunLog, resume: bool = False, resume_anyway: bool = False) -> int:
    """Run training to config.epochs (or config.steps), from the newest checkpoint with `resume` (resume_anyway: even
    on different data, see `setup`); returns 0. Raises NonFiniteLoss, Interrupted (SIGTERM / SIGINT), ValueError,
    OSError."""
    stop = StopSignals()
    with stop.installed():
        run, state = setup(config, log, stop, resume, resume_anyway)
        while state.step < run.total_steps:
            state = end_of_epoch(run, *train_epoch(run, state))
        finish(run, state)
    return 0
