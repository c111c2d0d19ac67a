"""Training configuration: one frozen dataclass whose defaults are the paper's recipe, and named recipes.

Every training option is one field of `TrainConfig`, with its help text, its check and whether it shapes the
trajectory of a run (a resumed run must keep those) in the field's metadata. The command line (`train.py`) is
generated from these fields, so adding an option touches this file only.
"""

import dataclasses
import os
from dataclasses import dataclass

from pcjax.cli import above as _above
from pcjax.cli import at_least as _at_least
from pcjax.cli import check_fields, option
from pcjax.cli import flag_of as flag_of  # re-exported: the flag of a TrainConfig field
from pcjax.datasets import trainable
from pcjax.limits import (
    DEFAULT_IMAGE_SIZE,
    MIN_IMAGE_SIZE,
)  # the range rules of every boundary (pcjax.limits)
from pcjax.model import BACKBONES
from pcjax.train_step import StepConfig

ARCHS = tuple(BACKBONES)
WEIGHTINGS = ("linear", "sqrt", "square", "sin", "sinsin")
PRECISIONS = ("f32", "bf16")


def _option(default, help: str, *, check=None, choices=None, trajectory=False, flag=None):
    """A command-line option field (pcjax.cli.option) that also says whether it shapes the run's trajectory (resume
    refuses a change). Every float must be finite besides (TrainConfig.__post_init__)."""
    return option(default, help, check=check, choices=choices, flag=flag, trajectory=trajectory)


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Defaults: the paper's recipe (ResNet-50, batch 32, 15 epochs, Adam lr 1e-4 with L2 5e-4,
    lr / 10 from epoch 12, PoseNCE κ = 1, τ = 0.5, linear weighting, flip and ±15° rotation)."""

    dataset: str | None = _option(
        None, f"{' | '.join(trainable())} | path of an annotation table (CSV)", trajectory=True
    )
    data_root: str | None = _option(None, "dataset folder; table image paths are relative to it")
    synthetic_images: int = _option(
        4000, "images to render when building a built-in dataset (synthetic, procedural)", check=_at_least(1)
    )
    arch: str = _option("resnet50", "encoder architecture", choices=ARCHS, trajectory=True)
    init: str | None = _option(
        None, "weights file from `pcjax-convert` (encoder, optionally head); default random", trajectory=True
    )
    bs: int = _option(
        32,
        "global batch size (originals; each adds flipped, rotated and positive views)",
        check=_at_least(1),
        trajectory=True,
    )
    epochs: int = _option(15, "epochs", check=_at_least(1))
    lr: float = _option(1e-4, "learning rate of the head", check=_at_least(0.0), trajectory=True)
    lr_feat: float = _option(
        1e-4,
        "learning rate of the encoder (0 freezes it, batch norm included)",
        check=_at_least(0.0),
        trajectory=True,
    )
    lr_step: int | None = _option(
        12,
        "lr / 10 from this epoch on, counting from 1 (reference rule); 0: never",
        check=_at_least(0),
        trajectory=True,
    )
    tau: float = _option(0.5, "PoseNCE temperature", check=_above(0.0), trajectory=True)
    weighting: str = _option("linear", "PoseNCE weighting of the pose distance", choices=WEIGHTINGS, trajectory=True)
    pose_nce: float = _option(1.0, "κ, weight of PoseNCE (0: angle loss only)", check=_at_least(0.0), trajectory=True)
    info_nce: bool = _option(False, "InfoNCE instead of PoseNCE (uniform weights of the negatives)", trajectory=True)
    flip: bool = _option(True, "horizontally flipped views", trajectory=True)
    rot: float = _option(
        15.0,
        "rotated views by ±ROT degrees (0: none)",
        check=lambda v: 0.0 <= v <= 180.0 or "must be in [0, 180] degrees",
        trajectory=True,
    )
    shot: int | None = _option(
        None,
        "train on SHOT rows per class (ObjectNet3D: few-shot over all classes)",
        check=_at_least(1),
        trajectory=True,
    )
    skip_bad: bool = _option(
        False,
        "leave out rows whose image is missing or unreadable or whose box is not inside it (counted in the log) and "
        "replace training samples whose image fails to decode, instead of stopping with an error",
        trajectory=True,
    )
    image_size: int = _option(
        DEFAULT_IMAGE_SIZE, "crop side in pixels", check=_at_least(MIN_IMAGE_SIZE), trajectory=True
    )
    precision: str = _option("f32", "bf16: bf16 activations, f32 params/optimiser", choices=PRECISIONS, trajectory=True)
    seed: int = _option(0, "random seed of the model and the data order", check=_at_least(0), trajectory=True)
    out: str | None = _option(None, "run folder (default runs/<dataset>)")
    steps: int | None = _option(None, "stop after this many steps in total (quick runs)", check=_at_least(1))
    save_every: int = _option(0, "also checkpoint every N steps (0: only at epoch ends)", check=_at_least(0))
    workers: int = _option(4, "image loading threads (0: in the training thread)", check=_at_least(0))
    eval_bs: int = _option(64, "batch size of validation", check=_at_least(1))
    eval: bool = _option(True, "validate after every epoch and evaluate at the end")
    log_every: float = _option(10.0, "seconds between progress lines when not on a terminal", check=_above(0))

    def __post_init__(self):
        check_fields(self)

    @property
    def run_folder(self) -> str:
        """--out, else runs/<dataset name or table file stem>."""
        if self.out is not None:
            return self.out
        return os.path.join("runs", os.path.splitext(os.path.basename(self.dataset or "run"))[0])

    def trajectory(self) -> dict:
        """The options a resumed run must keep, {name: value}."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.metadata["trajectory"]}

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def step_config(self) -> StepConfig:
        """The static options of the compiled training step."""
        return StepConfig(
            pose_nce=self.pose_nce,
            tau=self.tau,
            weighting="uniform" if self.info_nce else self.weighting,
            freeze_encoder=self.lr_feat == 0,
            precision=self.precision,
        )


PAPER = TrainConfig()
RECIPES = {
    # ResNet-18 from scratch on the built-in procedural benchmark (80 base classes train, 20 novel ones never seen)
    # at 32 px, a higher learning rate for random weights, lr / 10 for the last 3 of 13 epochs; 20 minutes on a
    # 2-core 2.0 GHz Xeon, the rendering of the set included (docs/demo.md has the runs and the timing).
    "demo": dataclasses.replace(
        PAPER,
        dataset="procedural",
        data_root=os.path.join("data", "procedural"),
        synthetic_images=6000,
        arch="resnet18",
        epochs=13,
        lr=1e-3,
        lr_feat=1e-3,
        lr_step=11,
        image_size=32,
        out=os.path.join("runs", "demo"),
        workers=2,
    ),
    "pascal3d": dataclasses.replace(PAPER, dataset="pascal3d"),
    # The reference's ObjectNet3D script: train on the 80 base classes, 10 epochs, lr / 10 from epoch 8.
    "objectnet3d-zero-shot": dataclasses.replace(PAPER, dataset="objectnet3d", epochs=10, lr_step=8),
    # Fine-tune the zero-shot model (--init with its head) on 10 images of every class at lr 1e-5, no decay.
    "objectnet3d-few-shot": dataclasses.replace(
        PAPER, dataset="objectnet3d", shot=10, lr=1e-5, lr_feat=1e-5, epochs=10, lr_step=0
    ),
}
NEEDS_INIT = ("objectnet3d-few-shot",)
