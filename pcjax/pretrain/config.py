"""Pretraining configuration: one frozen dataclass whose defaults are MoCo v2's (Chen et al. 2020 and the official
main_moco.py with --mlp --aug-plus --cos --moco-t 0.2). The command line (`python -m pcjax.pretrain`) is generated
from its fields, as train.py's is from pcjax.config.TrainConfig."""

import dataclasses
import os
from dataclasses import dataclass

from pcjax import moco
from pcjax.config import ARCHS, MIN_IMAGE_SIZE, _above, _at_least, _option, check_fields
from pcjax.datasets import DATASETS

SPLITS = ("train", "all")
CROPS = ("image", "box")


@dataclass(frozen=True)
class PretrainConfig:
    """One pretraining run. Defaults: MoCo v2 (ResNet-50, projection 2048-2048-128, K = 65536 keys, m = 0.999,
    τ = 0.2, batch 256, SGD lr 0.03·B/256 with momentum 0.9 and weight decay 1e-4, cosine schedule, 200 epochs,
    224 px crops)."""

    dataset: str | None = _option(
        None, f"images of a dataset table: {' | '.join(DATASETS)} | path of a table (CSV)", trajectory=True
    )
    data_root: str | None = _option(None, "dataset folder; table image paths are relative to it")
    split: str = _option(
        "train",
        "table rows whose images are used (train: the dataset's training rows)",
        choices=SPLITS,
        trajectory=True,
    )
    crop: str = _option(
        "image",
        "table mode: whole images (each once) or the rows' object boxes (one sample per row)",
        choices=CROPS,
        trajectory=True,
    )
    images: str | None = _option(None, "a folder of images (searched recursively) instead of a table", trajectory=True)
    mcap: str | None = _option(None, "an MCAP recording instead of a table (with --image-topic)", trajectory=True)
    image_topic: str | None = _option(None, "the MCAP recording's image topic", trajectory=True)
    arch: str = _option("resnet50", "encoder architecture", choices=ARCHS, trajectory=True)
    dim: int = _option(moco.DIM, "output width of the projection MLP", check=_at_least(1), trajectory=True)
    queue: int = _option(moco.QUEUE, "K, keys in the queue (a multiple of --bs)", check=_at_least(1), trajectory=True)
    m: float = _option(
        moco.KEY_MOMENTUM,
        "momentum of the key encoder",
        check=lambda v: 0.0 <= v <= 1.0 or "must be in [0, 1]",
        trajectory=True,
    )
    tau: float = _option(moco.TAU, "softmax temperature τ", check=_above(0.0), trajectory=True)
    bs: int = _option(256, "global batch size (images; two views each)", check=_at_least(1), trajectory=True)
    epochs: int = _option(200, "epochs (the cosine schedule spans them)", check=_at_least(1), trajectory=True)
    lr: float | None = _option(None, "SGD learning rate (default 0.03·bs/256)", check=_above(0.0), trajectory=True)
    momentum: float = _option(
        moco.SGD_MOMENTUM, "SGD momentum", check=lambda v: 0.0 <= v < 1.0 or "must be in [0, 1)", trajectory=True
    )
    wd: float = _option(moco.WEIGHT_DECAY, "SGD weight decay (L2, torch's)", check=_at_least(0.0), trajectory=True)
    image_size: int = _option(224, "crop side in pixels", check=_at_least(MIN_IMAGE_SIZE), trajectory=True)
    seed: int = _option(
        0, "random seed of the model, the data order and the augmentations", check=_at_least(0), trajectory=True
    )
    out: str | None = _option(None, "run folder (default runs/pretrain-<source>)")
    steps: int | None = _option(None, "stop after this many steps in total (quick runs)", check=_at_least(1))
    save_every: int = _option(0, "also checkpoint every N steps (0: only at epoch ends)", check=_at_least(0))
    workers: int = _option(4, "image loading threads (0: in the training thread)", check=_at_least(0))
    log_every: float = _option(10.0, "seconds between progress lines when not on a terminal", check=_above(0))

    def __post_init__(self):
        check_fields(self)
        given = [
            flag
            for flag, value in (("--dataset", self.dataset), ("--images", self.images), ("--mcap", self.mcap))
            if value is not None
        ]
        if len(given) > 1:
            raise ValueError(f"{' and '.join(given)} are exclusive: pretrain on one source")
        if (self.mcap is None) != (self.image_topic is None):
            raise ValueError("--mcap and --image-topic go together")
        moco.check_sizes(self.queue, self.bs)

    @property
    def source(self) -> str | None:
        """The images' source as given (table, folder or recording), None when none is."""
        return self.dataset or self.images or self.mcap

    @property
    def run_folder(self) -> str:
        """--out, else runs/pretrain-<dataset name, folder name or file stem>."""
        if self.out is not None:
            return self.out
        name = os.path.splitext(os.path.basename(os.path.normpath(self.source or "run")))[0]
        return os.path.join("runs", f"pretrain-{name}")

    @property
    def base_lr(self) -> float:
        return self.lr if self.lr is not None else moco.default_lr(self.bs)

    def trajectory(self) -> dict:
        """The options a resumed run must keep, {name: value}."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.metadata["trajectory"]}

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def step_config(self) -> moco.StepConfig:
        return moco.StepConfig(tau=self.tau, m=self.m)


DEFAULTS = PretrainConfig()
