"""The pretraining run: setup, epochs of MoCo v2 steps pmapped over the local devices, checkpoints, the outputs.

Writes under the run folder: train.log, metrics.jsonl (one JSON object per step and per epoch), checkpoints/step-…/
(pcjax.checkpoint: every epoch and every save_every steps, the newest two kept; what --resume continues exactly),
and at the end weights.safetensors (the query encoder's ResNet as a pcjax weights file, which `train.py --init`
takes) and, when torch is installed, moco_v2.pth.tar in the official MoCo layout (pcjax.convert's save_moco_checkpoint).
Errors as train.py's (pcjax.training): NonFiniteLoss, Interrupted (SIGTERM / SIGINT: the step finishes and is
checkpointed), ValueError / OSError for bad input.
"""

import dataclasses
import os
import time
from dataclasses import dataclass, field

from pcjax.pretrain.config import PretrainConfig
from pcjax.runlog import Progress, RunLog, format_duration
from pcjax.training import Interrupted, NonFiniteLoss, StopSignals

WEIGHTS = "weights.safetensors"
TORCH_CHECKPOINT = "moco_v2.pth.tar"
RUN_OUTPUTS = (WEIGHTS, TORCH_CHECKPOINT)


@dataclass
class Run:
    """What a pretraining run holds between steps."""

    config: PretrainConfig
    log: RunLog
    source: object
    per_epoch: int
    total_steps: int
    devices: list
    p_step: object
    replicated: tuple
    step: int = 0
    last_saved: str | None = None
    start_time: float = field(default_factory=time.perf_counter)
    progress: Progress | None = None
    stop: StopSignals = field(default_factory=StopSignals)

    @property
    def out(self) -> str:
        return self.config.run_folder


def check_resumable(meta: dict, config: PretrainConfig, per_epoch: int, path: str) -> None:
    """ValueError naming every trajectory option that differs from the checkpoint's run."""
    from pcjax.config import flag_of

    saved = meta.get("config", {}) if isinstance(meta.get("config"), dict) else {}
    flags = {f.name: flag_of(f) for f in dataclasses.fields(PretrainConfig)}
    differ = []
    for name, value in config.trajectory().items():
        before = saved.get(name)
        if _comparable(before) != _comparable(value):
            differ.append(f"{flags[name]}: {before!r} -> {value!r}")
    if meta.get("kind") != "moco":
        differ.append("the checkpoint is not a pretraining run's")
    elif meta.get("steps_per_epoch") != per_epoch:
        differ.append(f"steps per epoch: {meta.get('steps_per_epoch')} -> {per_epoch}")
    if differ:
        raise ValueError(f"cannot resume {path} with different settings: " + "; ".join(differ))


def _comparable(value):
    return os.path.realpath(value) if isinstance(value, str) and os.path.exists(value) else value


def setup(config: PretrainConfig, log: RunLog, resume: bool = False) -> Run:
    """Open the images, build the model and the compiled step, or (resume) continue the newest checkpoint."""
    import jax

    from pcjax import checkpoint, moco
    from pcjax import train_step as ts
    from pcjax.data import loader
    from pcjax.pretrain.sources import open_source

    devices = jax.local_devices()
    if jax.process_count() != 1:
        raise ValueError("pretraining runs in one process (over its local devices)")
    if config.bs % len(devices):
        raise ValueError(f"--bs {config.bs} must split evenly over {len(devices)} local devices")
    source = open_source(config, log)
    per_epoch = loader.steps_per_epoch(source.count, config.bs)
    if per_epoch == 0:
        raise ValueError(f"{source.description}: fewer than one batch of {config.bs}")
    total_steps = config.epochs * per_epoch if config.steps is None else min(config.steps, config.epochs * per_epoch)

    init = jax.jit(moco.init, static_argnums=1, static_argnames=("dim", "queue_size"))
    params, state = init(jax.random.key(config.seed), config.arch, dim=config.dim, queue_size=config.queue)
    p_step = moco.shared_pmap_step(config.momentum, config.wd, config.step_config())
    optimizer = moco.sgd(config.base_lr, per_epoch, config.epochs, momentum=config.momentum, weight_decay=config.wd)
    opt_state = ts.initial_opt_state(optimizer, params["encoder_q"])

    step, last_saved = 0, checkpoint.latest(config.run_folder) if resume else None
    if resume and last_saved is None:
        log.info(f"--resume: no checkpoint under {checkpoint.checkpoint_dir(config.run_folder)} yet, starting afresh")
        log.truncate_after(0)
    elif resume:
        params, state, opt_state, meta = checkpoint.load(last_saved, opt_state, like=(params, state))
        check_resumable(meta, config, per_epoch, last_saved)
        step = int(meta["step"])
        log.truncate_after(step)
        log.info(f"resumed {last_saved}: step {step} (epoch {step // per_epoch + 1}, batch {step % per_epoch})")

    log.info(f"images: {source.description}")
    bn = "shuffle-BN over" if len(devices) > 1 else "batch norm over the whole batch on"
    width = params["encoder_q"]["fc"]["0"]["weight"].shape[0]
    log.info(
        f"MoCo v2 {config.arch} at {config.image_size} px, projection {width}-{width}-{config.dim}, queue "
        f"{config.queue}, m {config.m}, τ {config.tau}; batch {config.bs}, {bn} "
        f"{len(devices)} {devices[0].platform} device(s); {per_epoch} steps/epoch, {total_steps} steps; SGD lr "
        f"{config.base_lr:g} (cosine over {config.epochs} epochs), momentum {config.momentum}, weight decay {config.wd}"
    )
    if len(devices) == 1:
        log.info(
            "note: one device, so batch norm sees the whole batch (shuffle-BN needs several devices; on a CPU, "
            "XLA_FLAGS=--xla_force_host_platform_device_count=N makes N; docs/pretraining.md)"
        )
    log.record({"kind": "config", "step": step, **config.as_dict(), "images": source.count})
    return Run(
        config=config,
        log=log,
        source=source,
        per_epoch=per_epoch,
        total_steps=total_steps,
        devices=devices,
        p_step=p_step,
        replicated=ts.replicate((params, state, opt_state), devices),
        step=step,
        last_saved=last_saved,
    )


def _save(run: Run) -> None:
    from pcjax import checkpoint
    from pcjax import train_step as ts

    if run.last_saved and run.last_saved.endswith(f"step-{run.step:09d}"):
        return
    params, state, opt_state = ts.unreplicate(run.replicated)
    meta = {
        "kind": "moco",
        "step": run.step,
        "epoch": run.step // run.per_epoch,
        "step_in_epoch": run.step % run.per_epoch,
        "steps_per_epoch": run.per_epoch,
        "images": run.source.count,
        "config": run.config.as_dict(),
    }
    run.last_saved = checkpoint.save(run.out, params=params, state=state, opt_state=opt_state, meta=meta)


def _finish_step(run: Run, done_step: int, metrics, lr: float) -> dict:
    from pcjax import train_step as ts

    metrics = {k: float(v) for k, v in ts.unreplicate(metrics).items()}
    epoch = (done_step - 1) // run.per_epoch + 1
    if metrics["finite"] != 1.0:
        raise NonFiniteLoss(
            f"non-finite loss ({metrics['loss']}) or gradient (norm {metrics['grad_norm']}) at step {done_step} "
            f"(epoch {epoch}); the step was discarded. Last good checkpoint: {run.last_saved or 'none'}"
        )
    note = f"epoch {epoch}/{run.config.epochs} | loss {metrics['loss']:.3f} acc1 {metrics['acc1']:.1f}%"
    run.progress.update(done_step * run.config.bs, note=note)
    elapsed = round(time.perf_counter() - run.start_time, 3)
    record = {"kind": "step", "step": done_step, "epoch": epoch, "lr": lr, "time_s": elapsed}
    run.log.record(record | {k: round(v, 6) for k, v in metrics.items() if k != "finite"})
    return metrics


def run_epoch(run: Run) -> dict:
    """Steps from run.step to the end of its epoch (or to total_steps). Returns the mean loss and accuracies."""
    import jax

    from pcjax import moco
    from pcjax import train_step as ts
    from pcjax.pretrain.sources import batches

    config, epoch = run.config, run.step // run.per_epoch
    lr = moco.learning_rate(ts.unreplicate(run.replicated[2]))
    data = batches(
        run.source,
        batch_size=config.bs,
        seed=config.seed,
        epoch=epoch,
        image_size=config.image_size,
        start_step=run.step - epoch * run.per_epoch,
        workers=config.workers,
    )
    sums, pending = {}, None
    num = len(run.devices)

    def finish(pending):
        for name, value in _finish_step(run, *pending, lr).items():
            sums[name] = sums.get(name, 0.0) + value
        sums["count"] = sums.get("count", 0) + 1

    try:
        with data, run.stop.deferring():
            for batch in data:
                key = ts.replicate(moco.step_key(config.seed, run.step), run.devices)
                device_batch = ts.shard(moco.device_batch(batch["query"], batch["key"], num), run.devices)
                *carry, metrics = run.p_step(*run.replicated, device_batch, key)
                run.replicated = tuple(carry)
                if pending is not None:  # metrics read one step late: the host prepares the next batch meanwhile
                    finish(pending)
                run.step += 1
                pending = (run.step, metrics)
                saving = config.save_every and run.step % config.save_every == 0
                if saving or run.stop.signum is not None or run.step >= run.total_steps:
                    finish(pending)
                    pending = None
                    if saving or run.stop.signum is not None:
                        _save(run)
                if run.stop.signum is not None:
                    raise Interrupted(run.stop.signum, f"stopped after step {run.step} of {run.total_steps}")
                if run.step >= run.total_steps:
                    break
            if pending is not None:
                finish(pending)
    except BaseException:
        jax.block_until_ready(run.replicated)
        raise
    count = sums.pop("count", 0)
    return {name: value / count for name, value in sums.items()} if count else {}


def write_outputs(run: Run) -> None:
    """weights.safetensors (the query encoder's ResNet) and, with torch, the official-layout checkpoint."""
    from pcjax import moco, model
    from pcjax import train_step as ts

    params, state, opt_state = ts.unreplicate(run.replicated)
    epochs_done = run.step // run.per_epoch
    weights = os.path.join(run.out, WEIGHTS)
    meta = {
        "source": "python -m pcjax.pretrain (MoCo v2 encoder_q)",
        "step": str(run.step),
        "epochs": str(epochs_done),
        "image_size": str(run.config.image_size),
        "images": run.source.description,
    }
    model.save(weights, {"encoder": moco.backbone_of(params["encoder_q"])}, {"encoder": state["encoder_q"]}, meta)
    run.log.info(f"wrote {weights} (train.py --init takes it)")
    try:
        from pcjax import convert
    except ImportError as error:
        run.log.info(f"no {TORCH_CHECKPOINT}: torch is not installed ({error}); install it and --resume to write it")
        return
    path = os.path.join(run.out, TORCH_CHECKPOINT)
    lr = moco.cosine_lr(run.config.base_lr, 1, run.config.epochs)(max(epochs_done - 1, 0))
    convert.save_moco_checkpoint(
        path,
        params,
        state,
        epoch=epochs_done,
        momentum_buffers=moco.momentum_buffers(opt_state),
        lr=float(lr),
        momentum=run.config.momentum,
        weight_decay=run.config.wd,
    )
    run.log.info(f"wrote {path} (the official MoCo layout; train.py --init takes it too)")


def pretrain(config: PretrainConfig, log: RunLog, resume: bool = False) -> int:
    """Run MoCo v2 to config.epochs (or config.steps), from the newest checkpoint with `resume`; returns 0.
    Raises NonFiniteLoss, Interrupted, ValueError, OSError."""
    stop = StopSignals()
    with stop.installed():
        run = setup(config, log, resume)
        run.stop = stop
        run.progress = Progress(
            run.total_steps * config.bs, label="pretraining", every_s=config.log_every, skip_first=True
        )
        while run.step < run.total_steps:
            means = run_epoch(run)
            if run.step % run.per_epoch == 0 and means:
                with run.stop.deferring():
                    _save(run)
                epoch = run.step // run.per_epoch
                log.info(
                    f"epoch {epoch}: loss {means['loss']:.3f} acc1 {means['acc1']:.1f}% acc5 {means['acc5']:.1f}% | "
                    f"{format_duration(time.perf_counter() - run.start_time)} elapsed"
                )
                log.record(
                    {
                        "kind": "epoch",
                        "step": run.step,
                        "epoch": epoch,
                        "images_per_s": run.progress.rate,
                        **{f"train_{k}": v for k, v in means.items()},
                    }
                )
        with run.stop.deferring():
            _save(run)
        log.info(f"pretraining done: {run.step} steps in {format_duration(time.perf_counter() - run.start_time)}")
        write_outputs(run)
    return 0
