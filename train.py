"""Train PoseContrast (angle loss + PoseNCE) with a jit-compiled step pmapped over the local devices.

    python train.py                                   # the demo: synthetic dataset, small model, a few minutes
    python train.py --dataset pascal3d --data-root data/Pascal3D --init moco_v2.safetensors --out runs/p3d
    python train.py --dataset path/to/table.csv --data-root path/to/images --arch resnet18 --image-size 96
    python train.py --out runs/p3d --resume ...       # continue the newest checkpoint of runs/p3d exactly

Defaults are the paper's recipe (ResNet-50, batch 32, 15 epochs, Adam lr 1e-4 with L2 5e-4, lr/10 from epoch
12, PoseNCE κ = 1, τ = 0.5, linear weighting, flip and ±15° rotation). Writes under --out: train.log,
metrics.jsonl (one JSON object per step and per epoch), checkpoints/step-…/ (every epoch and every
--save-every steps; the newest two are kept), weights.safetensors, curves.png and the final evaluation.

Several machines: run the same command on each, with --coordinator HOST:PORT --num-processes N --process-id I
(or JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID, or --distributed to let JAX detect a
SLURM / Open MPI / Kubernetes cluster). Each process loads its share of every batch; process 0 writes.
"""

import argparse
import json
import math
import os
import sys
import time

import numpy as np

import evaluate as ev

REFERENCE = {
    "dataset": None,
    "data_root": None,
    "arch": "resnet50",
    "bs": 32,
    "epochs": 15,
    "lr": 1e-4,
    "lr_feat": 1e-4,
    "lr_step": 12,
    "image_size": 224,
    "out": None,
    "workers": 4,
}
# The demo: ResNet-18 from scratch on the synthetic set at 32 px, a higher learning rate for random weights, the
# full recipe otherwise (lr / 10 for the last two epochs); 6 epochs of 79 steps take about 5 minutes on 2 CPU cores.
DEMO = {
    "dataset": "synthetic",
    "data_root": os.path.join("data", "synthetic"),
    "arch": "resnet18",
    "bs": 32,
    "epochs": 6,
    "lr": 1e-3,
    "lr_feat": 1e-3,
    "lr_step": 5,
    "image_size": 32,
    "out": os.path.join("runs", "demo"),
    "workers": 2,
}
DEMO_IMAGES = 4000
SYNTHETIC_SEED = 0
# options that change the trajectory of a run: a resumed run must use the same values
TRAJECTORY_KEYS = (
    "dataset",
    "arch",
    "init",
    "bs",
    "lr",
    "lr_feat",
    "lr_step",
    "tau",
    "weighting",
    "pose_nce",
    "info_nce",
    "flip",
    "rot",
    "shot",
    "image_size",
    "precision",
    "seed",
)


class NonFiniteLoss(RuntimeError):
    """The loss or the gradient of a step was NaN or infinite."""


# ---------------------------------------------------------------------------------------------- command line


def parse_args(argv):
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__
    )
    add = parser.add_argument
    add("--demo", action="store_true", help="the demo's settings (also what no arguments at all means)")
    add("--dataset", help="pascal3d | objectnet3d | synthetic | path of an annotation table (CSV)")
    add("--data-root", help="dataset folder; table image paths are relative to it")
    add("--synthetic-images", type=int, default=DEMO_IMAGES, help="images to render when building --dataset synthetic")
    add("--arch", choices=("resnet18", "resnet34", "resnet50", "resnet101"))
    add("--init", help="weights file from `python -m convert` (encoder, optionally head); default random")
    add("--bs", type=int, help="global batch size (originals; each adds flipped, rotated and positive views)")
    add("--epochs", type=int)
    add("--lr", type=float, help="learning rate of the head")
    add("--lr-feat", type=float, help="learning rate of the encoder (0 freezes it, batch norm included)")
    add("--lr-step", type=int, help="lr / 10 from this epoch on, counting from 1 (reference rule)")
    add("--tau", type=float, default=0.5, help="PoseNCE temperature")
    add("--weighting", default="linear", choices=("linear", "sqrt", "square", "sin", "sinsin"))
    add("--pose-nce", type=float, default=1.0, help="κ, weight of PoseNCE (0: angle loss only)")
    add("--info-nce", action="store_true", help="InfoNCE instead of PoseNCE (uniform weights of the negatives)")
    add("--no-flip", dest="flip", action="store_false", help="no horizontally flipped views")
    add("--rot", type=float, default=15.0, help="rotated views by ±ROT degrees (0: none)")
    add("--shot", type=int, help="train on SHOT rows per class (ObjectNet3D: few-shot over all classes)")
    add("--image-size", type=int, help="crop side in pixels")
    add("--precision", choices=("f32", "bf16"), default="f32", help="bf16: bf16 activations, f32 params/optimiser")
    add("--seed", type=int, default=0)
    add("--out", help="run folder (default runs/<dataset>)")
    add("--resume", action="store_true", help="continue from the newest checkpoint under --out")
    add("--steps", type=int, help="stop after this many steps in total (quick runs)")
    add("--save-every", type=int, default=0, help="also checkpoint every N steps")
    add("--workers", type=int, help="image loading threads")
    add("--eval-bs", type=int, default=64, help="batch size of validation")
    add("--no-eval", dest="eval", action="store_false", help="skip validation and the final evaluation")
    add("--log-every", type=float, default=10.0, help="seconds between progress lines when not on a terminal")
    add("--coordinator", default=os.environ.get("JAX_COORDINATOR_ADDRESS"), help="multi-host: HOST:PORT")
    add("--num-processes", type=int, default=_env_int("JAX_NUM_PROCESSES"), help="multi-host: process count")
    add("--process-id", type=int, default=_env_int("JAX_PROCESS_ID"), help="multi-host: this process's index")
    add("--distributed", action="store_true", help="multi-host with JAX's cluster auto-detection")
    args = parser.parse_args(argv)
    args.demo = args.demo or not argv
    preset = DEMO if args.demo else REFERENCE
    for key, value in preset.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.dataset is None:
        parser.error("--dataset is required (or run without arguments for the demo)")
    if args.out is None:
        args.out = os.path.join("runs", os.path.splitext(os.path.basename(args.dataset))[0])
    for name in ("bs", "epochs", "image_size", "lr_step"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.lr < 0 or args.lr_feat < 0:
        parser.error("learning rates must be >= 0")
    return args


def _env_int(name):
    value = os.environ.get(name)
    return int(value) if value not in (None, "") else None


def init_distributed(args) -> None:
    """jax.distributed.initialize when several processes are asked for (flags, env vars or --distributed)."""
    if not (args.coordinator or args.distributed or (args.num_processes or 1) > 1):
        return
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU-only runs need cross-process collectives
    jax.distributed.initialize(
        coordinator_address=args.coordinator,
        num_processes=args.num_processes,
        process_id=args.process_id,
        shutdown_timeout_seconds=3600,  # the others wait at exit while process 0 runs the final evaluation
    )


# ------------------------------------------------------------------------------------------------- logging


class RunLog:
    """Console + OUT/train.log + OUT/metrics.jsonl; silent (except errors) on processes other than 0."""

    def __init__(self, out: str, enabled: bool):
        self.enabled = enabled
        self.metrics_path = os.path.join(out, "metrics.jsonl")
        self._log = self._metrics = None
        if enabled:
            os.makedirs(out, exist_ok=True)
            self._log = open(os.path.join(out, "train.log"), "a")
            self._metrics = open(self.metrics_path, "a")

    def info(self, text: str) -> None:
        if not self.enabled:
            return
        print(text, flush=True)
        self._log.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {text}\n")
        self._log.flush()

    def error(self, text: str) -> None:
        print(f"error: {text}", file=sys.stderr, flush=True)
        if self.enabled:
            self._log.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} error: {text}\n")
            self._log.flush()

    def record(self, entry: dict) -> None:
        if self.enabled:
            self._metrics.write(json.dumps(entry) + "\n")
            self._metrics.flush()

    def truncate_after(self, step: int) -> None:
        """Drop records past `step` (left by an interrupted run that is being resumed from `step`)."""
        if not self.enabled:
            return
        self._metrics.close()
        kept = [line for line in _read_lines(self.metrics_path) if json.loads(line).get("step", 0) <= step]
        from pcjax.files import atomic_write_bytes

        atomic_write_bytes(self.metrics_path, "".join(line + "\n" for line in kept).encode())
        self._metrics = open(self.metrics_path, "a")

    def close(self) -> None:
        for handle in (self._log, self._metrics):
            if handle is not None:
                handle.close()


def _read_lines(path):
    if not os.path.isfile(path):
        return []
    with open(path) as f:
        return [line.strip() for line in f if line.strip()]


class Progress:
    """One status line: epoch, step, loss, Acc30 of the batch, images/s (originals) and ETA.

    Rewritten in place on a terminal, else printed every `every_s` seconds. The first step (compilation)
    is left out of the speed.
    """

    def __init__(self, total_steps: int, start_step: int, batch_size: int, every_s: float, enabled: bool):
        self.total, self.batch_size, self.every_s, self.enabled = total_steps, batch_size, every_s, enabled
        self.tty = sys.stderr.isatty()
        self.t0 = self.first_step = None
        self.last_print = -math.inf
        self.start_step = start_step

    def update(self, step: int, epoch: int, epochs: int, in_epoch: int, per_epoch: int, metrics: dict) -> float:
        """Report step `step` (1-based, global) done. Returns images/s (nan until measurable)."""
        now = time.perf_counter()
        if self.t0 is None:
            self.t0, self.first_step = now, step
        timed = step - self.first_step
        rate = timed * self.batch_size / (now - self.t0) if timed else math.nan
        eta = (self.total - step) * self.batch_size / rate if timed else math.nan
        if not self.enabled:
            return rate
        line = (
            f"epoch {epoch + 1}/{epochs} step {in_epoch}/{per_epoch} | loss {metrics['loss']:.3f} "
            f"acc30 {metrics['acc30']:.3f} | {rate:6.1f} img/s | ETA {_duration(eta)}"
        )
        if self.tty:
            sys.stderr.write("\r" + line.ljust(100))
            if step == self.total:
                sys.stderr.write("\n")
            sys.stderr.flush()
        elif now - self.last_print >= self.every_s or step == self.total:
            self.last_print = now
            print(line, file=sys.stderr, flush=True)
        return rate

    def end_line(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--"
    minutes, secs = divmod(int(round(seconds)), 60)
    return f"{minutes}m{secs:02d}s" if minutes else f"{secs}s"


# -------------------------------------------------------------------------------------------------- data


def ensure_synthetic(table_path: str, root: str, images: int, log: RunLog) -> None:
    """Render the synthetic dataset into `root` when its table is absent (every process may try; one wins)."""
    if os.path.isfile(table_path):
        return
    from pcjax.data import synthetic

    log.info(f"building the synthetic dataset: {images} images into {root} (seed {SYNTHETIC_SEED})")
    start = time.perf_counter()
    try:
        synthetic.build_dataset(root, images=images, seed=SYNTHETIC_SEED, size=128)
    except FileExistsError:
        if not os.path.isfile(table_path):
            raise
    log.info(f"  done in {time.perf_counter() - start:.0f} s")


def training_rows(kind: str, table, args):
    """(train rows, validation rows) of the reference for each kind of dataset."""
    from pcjax.data import synthetic
    from pcjax.data import table as tables

    if kind == "pix3d":
        raise ValueError("Pix3D is test-only in the paper: train on Pascal3D+, then run evaluate.py on Pix3D")
    if kind == "objectnet3d":
        train = (
            tables.zero_shot_train(table) if args.shot is None else tables.few_shot_train(table, args.shot, args.seed)
        )
        return train, tables.zero_shot_eval(table)
    exclude = synthetic.UNSEEN_CLASSES if kind == "synthetic" else None
    train = tables.select(table, split="train", exclude=exclude, shot=args.shot, seed=args.seed)
    return train, tables.select(table, split="val")


# ------------------------------------------------------------------------------------------------- model


def initial_model(args, key, log: RunLog):
    """Random (params, state) for --arch, with the subtrees of the --init weights file put in (shapes checked)."""
    import jax

    from pcjax import model, resnet

    loaded_params, loaded_state = model.load(args.init) if args.init else ({}, {})
    if "encoder" in loaded_params:
        arch = resnet.arch_of(loaded_params["encoder"])
        if arch != args.arch:
            raise ValueError(f"--init {args.init} holds a {arch} encoder but --arch is {args.arch}")
    # one compiled init instead of a few hundred eagerly dispatched ops (seconds on CPU)
    params, state = jax.jit(model.init, static_argnums=1)(key, args.arch)
    if not args.init:
        return params, state
    for name in loaded_params:
        if name not in params:
            raise ValueError(f"--init {args.init}: unexpected part {name!r} (expected encoder and/or head)")
        for tree, loaded, what in ((params, loaded_params, "params"), (state, loaded_state, "state")):
            want = {k: np.shape(v) for k, v in model.flatten(tree[name]).items()}
            have = {k: np.shape(v) for k, v in model.flatten(loaded.get(name, {})).items()}
            if want != have:
                diff = sorted(set(want.items()) ^ set(have.items()))[:4]
                raise ValueError(f"--init {args.init}: {what}.{name} does not match {args.arch}: {diff}")
            tree[name] = jax_tree_copy(loaded[name]) if name in loaded else tree[name]
    log.info(f"initialised {', '.join(sorted(loaded_params))} from {args.init}; the rest at random")
    return params, state


def jax_tree_copy(tree):
    import jax
    import jax.numpy as jnp

    return jax.tree.map(jnp.asarray, tree)


def run_config(args) -> dict:
    keys = (*TRAJECTORY_KEYS, "epochs", "steps", "save_every", "data_root", "out", "workers")
    return {key: getattr(args, key) for key in keys}


# -------------------------------------------------------------------------------------------------- training


def train(args, log: RunLog) -> int:
    import jax

    from pcjax import checkpoint, model
    from pcjax import train_step as ts
    from pcjax.data import loader
    from pcjax.data import table as tables

    process_index, process_count = jax.process_index(), jax.process_count()
    is_main = process_index == 0
    devices = jax.local_devices()
    local_bs = args.bs // process_count
    if args.bs % process_count or local_bs % len(devices):
        raise ValueError(
            f"--bs {args.bs} must split evenly over {process_count} processes x {len(devices)} local devices"
        )

    kind, table_path, root = ev.resolve_dataset(args.dataset, args.data_root)
    if kind == "synthetic":
        ensure_synthetic(table_path, root, args.synthetic_images, log)
    table = tables.read_table(table_path, root=root)
    train_rows, val_rows = training_rows(kind, table, args)
    per_epoch = loader.steps_per_epoch(tables.num_rows(train_rows), args.bs)
    if per_epoch == 0:
        raise ValueError(
            f"{table_path}: {tables.num_rows(train_rows)} training rows, fewer than one batch of {args.bs}"
        )
    total_steps = args.epochs * per_epoch if args.steps is None else min(args.steps, args.epochs * per_epoch)
    decay_step = ts.decay_step_of(args.lr_step, per_epoch)

    key = jax.random.key(args.seed)
    params, state = initial_model(args, key, log)
    config = ts.StepConfig(
        pose_nce=args.pose_nce,
        tau=args.tau,
        weighting="uniform" if args.info_nce else args.weighting,
        freeze_encoder=args.lr_feat == 0,
        precision=args.precision,
    )
    optimizer, p_step = ts.recipe_step(lr=args.lr, lr_feat=args.lr_feat, decay_step=decay_step, config=config)
    opt_state = optimizer.init(params)

    step = 0
    if args.resume:
        found = checkpoint.latest(args.out)
        if found is None:
            log.info(f"--resume: no checkpoint under {checkpoint.checkpoint_dir(args.out)} yet, starting from scratch")
        else:
            params, state, opt_state, meta = checkpoint.load(found, opt_state, like=(params, state))
            _check_resumable(meta, args, per_epoch, found)
            step = int(meta["step"])
            log.truncate_after(step)
            log.info(f"resumed {found}: step {step} (epoch {step // per_epoch + 1}, batch {step % per_epoch})")

    log.info(
        f"{kind} {table_path}: {tables.num_rows(train_rows)} training rows, {tables.num_rows(val_rows)} validation rows"
    )
    log.info(
        f"{args.arch} at {args.image_size} px, batch {args.bs} over {process_count} process(es) x {len(devices)} "
        f"{devices[0].platform} device(s), {per_epoch} steps/epoch, {total_steps} steps, lr {args.lr} / "
        f"encoder {args.lr_feat} (÷10 from step {decay_step}), PoseNCE κ={args.pose_nce} τ={args.tau} "
        f"{config.weighting}, {args.precision}"
    )
    log.record({"kind": "config", "step": step, **run_config(args)})

    replicated = ts.replicate((params, state, opt_state), devices)
    progress = Progress(total_steps, step, args.bs, args.log_every, is_main)
    last_saved = checkpoint.latest(args.out) if args.resume else None
    rng_data = jax.random.key_data(key).tolist()

    def save(current_step):
        nonlocal last_saved
        if not is_main or (last_saved and last_saved.endswith(f"step-{current_step:09d}")):
            return
        host_params, host_state, host_opt = ts.unreplicate(replicated)
        meta = {
            "step": current_step,
            "epoch": current_step // per_epoch,
            "step_in_epoch": current_step % per_epoch,
            "steps_per_epoch": per_epoch,
            "rng": rng_data,
            "config": run_config(args),
        }
        last_saved = checkpoint.save(args.out, params=host_params, state=host_state, opt_state=host_opt, meta=meta)

    start_time = time.perf_counter()

    def finish_step(done_step, metrics, sums):
        """Check, report and log the metrics of step `done_step` (1-based); returns the images/s so far."""
        metrics = {k: float(v) for k, v in ts.unreplicate(metrics).items()}
        epoch_of, in_epoch = (done_step - 1) // per_epoch, (done_step - 1) % per_epoch + 1
        if metrics["finite"] != 1.0:
            raise NonFiniteLoss(
                f"non-finite loss ({metrics['loss']}) or gradient (norm {metrics['grad_norm']}) at step {done_step} "
                f"(epoch {epoch_of + 1}, batch {in_epoch} of {per_epoch}); the step was discarded. "
                f"Last good checkpoint: {last_saved or 'none'}"
            )
        rate = progress.update(done_step, epoch_of, args.epochs, in_epoch, per_epoch, metrics)
        lr_now = args.lr * (0.1 if done_step - 1 >= decay_step else 1.0)
        elapsed = round(time.perf_counter() - start_time, 3)
        log.record(
            {"kind": "step", "step": done_step, "epoch": epoch_of + 1, "lr": lr_now, "time_s": elapsed}
            | _rounded(metrics)
        )
        for name in ("loss", "loss_angle", "loss_nce", "acc30"):
            sums[name] = sums.get(name, 0.0) + metrics[name]
        sums["count"] = sums.get("count", 0) + 1
        return rate

    epoch = step // per_epoch
    while step < total_steps:
        epoch = step // per_epoch
        sums, rate = {}, math.nan
        batches = loader.train_batches(
            train_rows,
            root,
            batch_size=args.bs,
            seed=args.seed,
            epoch=epoch,
            image_size=args.image_size,
            flip=args.flip,
            rot_deg=args.rot,
            start_step=step - epoch * per_epoch,
            workers=args.workers,
            process_index=process_index,
            process_count=process_count,
        )
        with batches:
            # Metrics are read one step late, so the host prepares batch n+1 while the devices run step n.
            # The step whose metrics are checked last is always the one a checkpoint or validation will see.
            pending = None
            for batch in batches:
                device_batch = ts.device_batch(batch, len(devices), flip=args.flip, rotate=bool(args.rot))
                *new_replicated, metrics = p_step(*replicated, device_batch)
                replicated = tuple(new_replicated)
                if pending is not None:
                    rate = finish_step(*pending, sums)
                step += 1
                pending = (step, metrics)
                if (args.save_every and step % args.save_every == 0) or step >= total_steps or step % per_epoch == 0:
                    rate = finish_step(*pending, sums)
                    pending = None
                    if args.save_every and step % args.save_every == 0:
                        save(step)
                if step >= total_steps:
                    break
        count = sums.pop("count", 0)
        progress.end_line()
        if step % per_epoch == 0 and count:  # a whole epoch is done: validate and checkpoint
            entry = {"kind": "epoch", "step": step, "epoch": epoch + 1, "images_per_s": rate}
            entry.update({f"train_{k}": v / count for k, v in sums.items()})
            if is_main and args.eval:
                host_params, host_state = ts.unreplicate(replicated[:2])
                summary = ev.evaluate(
                    host_params, host_state, val_rows, root, batch_size=args.eval_bs, image_size=args.image_size
                )[0]
                entry.update({"val_acc30": summary["mean"]["acc30"], "val_mederr": summary["mean"]["mederr"]})
                entry.update({"val_acc30_global": summary["global"]["acc30"]})
                log.info(
                    f"epoch {epoch + 1}: train loss {entry['train_loss']:.3f} acc30 {entry['train_acc30']:.3f} | "
                    f"val acc30 {entry['val_acc30']:.3f} mederr {entry['val_mederr']:.1f}° (class means) | "
                    f"{_duration(time.perf_counter() - start_time)} elapsed"
                )
            log.record(entry)
            save(step)
    save(step)
    log.info(f"training done: {step} steps in {_duration(time.perf_counter() - start_time)}")
    if is_main:
        host_params, host_state = ts.unreplicate(replicated[:2])
        weights = os.path.join(args.out, "weights.safetensors")
        meta = {"image_size": str(args.image_size), "step": str(step), "dataset": args.dataset}
        model.save(weights, host_params, host_state, metadata=meta)
        log.info(f"wrote {weights}")
        plot_curves(log.metrics_path, os.path.join(args.out, "curves.png"))
        if args.eval:
            final_report(kind, host_params, host_state, train_rows, val_rows, root, args, log)
    return 0


def _check_resumable(meta: dict, args, per_epoch: int, path: str) -> None:
    saved = meta.get("config", {})
    differ = [
        f"{k}: {saved.get(k)!r} -> {getattr(args, k)!r}" for k in TRAJECTORY_KEYS if saved.get(k) != getattr(args, k)
    ]
    if meta.get("steps_per_epoch") != per_epoch:
        differ.append(f"steps per epoch: {meta.get('steps_per_epoch')} -> {per_epoch}")
    if differ:
        raise ValueError(f"cannot resume {path} with different settings: " + "; ".join(differ))


def _rounded(metrics: dict) -> dict:
    return {k: round(v, 6) for k, v in metrics.items() if k != "finite"}


# ------------------------------------------------------------------------------------------------- reporting


def final_report(kind, params, state, train_rows, val_rows, root, args, log: RunLog) -> None:
    """Per-class Acc30 / MedErr on the validation rows (synthetic: seen and unseen classes separately), chance and
    a prior-only baseline, the paper's figures where they exist; eval.json and eval.png under --out."""
    from pcjax import metrics
    from pcjax.data import synthetic
    from pcjax.data import table as tables

    if kind == "synthetic":
        unseen = np.isin(val_rows["cls_name"], synthetic.UNSEEN_CLASSES)
        groups = {"seen": tables.rows_take(val_rows, np.flatnonzero(~unseen))}
        groups["unseen"] = tables.rows_take(val_rows, np.flatnonzero(unseen))
    else:
        groups = {"val": val_rows}
    chance = ev.uniform_chance_acc(30.0)
    summaries, report = {}, {"chance_acc30_uniform": chance, "chance_mederr_uniform": ev.uniform_chance_median_deg()}
    report["groups"] = {}
    train_angles = tables.angles_of(train_rows)
    for name, rows in groups.items():
        if tables.num_rows(rows) == 0:
            continue
        summary = ev.evaluate(params, state, rows, root, batch_size=args.eval_bs, image_size=args.image_size)[0]
        prior = ev.mean_pose_baseline(train_angles, rows)
        summaries[name] = summary
        report["groups"][name] = {"summary": summary, "mean_pose_baseline": prior}
        log.info(f"\n{name} classes ({tables.num_rows(rows)} objects):\n{metrics.format_table(summary)}")
        log.info(
            f"  prior-only baseline (always the training set's mean pose): acc30 {prior['mean']['acc30']:.3f}, "
            f"mederr {prior['mean']['mederr']:.1f}° (class means)"
        )
    log.info(
        f"chance: uniformly random rotations have acc30 = (θ - sin θ)/π at θ = 30° = {chance:.4f} "
        f"and mederr {ev.uniform_chance_median_deg():.1f}°"
    )
    paper = ev.read_paper_tables(None) if kind in ev.PAPER_KEYS else None
    reference = ev.paper_rows(paper, kind) if paper else {}
    if reference and "val" in summaries:
        log.info("\nside by side with the paper:\n" + ev.side_by_side(summaries["val"], reference))
    ev.write_json(os.path.join(args.out, "eval.json"), report)
    ev.bar_chart(os.path.join(args.out, "eval.png"), summaries, f"{args.dataset}: {args.arch}", reference)
    log.info(f"wrote {os.path.join(args.out, 'eval.json')} and eval.png")


def plot_curves(metrics_path: str, png_path: str) -> None:
    """Training loss and Acc30 per step, validation Acc30 and MedErr per epoch -> PNG."""
    import matplotlib

    matplotlib.use("Agg")

    import matplotlib.pyplot as plt

    from pcjax.files import save_figure_png

    records = [json.loads(line) for line in _read_lines(metrics_path)]
    steps = [r for r in records if r.get("kind") == "step"]
    epochs = [r for r in records if r.get("kind") == "epoch"]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    if steps:
        x = [r["step"] for r in steps]
        for ax, key in ((axes[0], "loss"), (axes[1], "acc30")):
            y = np.array([r[key] for r in steps])
            ax.plot(x, y, alpha=0.3, label=f"train {key} (batch)")
            window = max(1, len(y) // 20)
            ax.plot(x[window - 1 :], np.convolve(y, np.ones(window) / window, mode="valid"), label="moving average")
    if epochs:
        x = [r["step"] for r in epochs]
        axes[1].plot(x, [r.get("val_acc30", np.nan) for r in epochs], "o-", label="val acc30 (class mean)")
        axes[2].plot(
            x, [r.get("val_mederr", np.nan) for r in epochs], "o-", color="C3", label="val mederr (class mean)"
        )
    for ax, title in zip(axes, ("loss", "Acc30", "MedErr (°)"), strict=True):
        ax.set_xlabel("step")
        ax.set_title(title)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_png(fig, png_path)


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    init_distributed(args)
    import jax

    log = RunLog(args.out, jax.process_index() == 0)
    started = time.perf_counter()
    try:
        if args.demo:
            log.info(
                "demo: ResNet-18 from scratch on the synthetic dataset (python train.py --help for the real thing)"
            )
        code = train(args, log)
        if args.demo:
            log.info(f"demo finished in {_duration(time.perf_counter() - started)}")
        return code
    except NonFiniteLoss as error:
        log.error(str(error))
        log.record({"kind": "error", "message": str(error)})
        return 3
    except (ValueError, FileExistsError, OSError) as error:
        log.error(str(error))
        return 1
    except KeyboardInterrupt:
        log.error("interrupted; continue with --resume (from the newest checkpoint)")
        return 130
    finally:
        log.close()


if __name__ == "__main__":
    sys.exit(main())
