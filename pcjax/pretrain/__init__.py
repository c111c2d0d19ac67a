"""MoCo v2 self-supervised pretraining: `python -m pcjax.pretrain` (docs/pretraining.md).

pcjax.moco holds the pure functions (loss, momentum update, queue, shuffle-BN, step); this package the run around
them: config (PretrainConfig, the command line's options), augment (MoCo v2's views in OpenCV/numpy), sources
(dataset tables, image folders, MCAP recordings), run (the loop, checkpoints, outputs) and weights (what
`train.py --init` reads). Importing it loads none of them.
"""
