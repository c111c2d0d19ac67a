"""A functional PyTorch forward pass straight from state_dicts, to check converted weights against (convert's
--verify, pcjax/convert/verify.py).

Independent of pcjax and of any torchvision install: it reads the torchvision / BaselineEstimator key names
directly. Eval mode only (batch norm uses the running statistics). Images NCHW.
"""

import torch
import torch.nn.functional as F

BN_EPS = 1e-5


def _bn(sd: dict, name: str, x):
    return F.batch_norm(
        x,
        sd[f"{name}.running_mean"],
        sd[f"{name}.running_var"],
        sd[f"{name}.weight"],
        sd[f"{name}.bias"],
        training=False,
        eps=BN_EPS,
    )


def _block(sd: dict, name: str, x, stride: int):
    """torchvision BasicBlock or Bottleneck (stride on the 3x3 conv), chosen by the presence of conv3."""
    if f"{name}.conv3.weight" in sd:
        y = F.relu(_bn(sd, f"{name}.bn1", F.conv2d(x, sd[f"{name}.conv1.weight"])))
        y = F.relu(_bn(sd, f"{name}.bn2", F.conv2d(y, sd[f"{name}.conv2.weight"], stride=stride, padding=1)))
        y = _bn(sd, f"{name}.bn3", F.conv2d(y, sd[f"{name}.conv3.weight"]))
    else:
        y = F.relu(_bn(sd, f"{name}.bn1", F.conv2d(x, sd[f"{name}.conv1.weight"], stride=stride, padding=1)))
        y = _bn(sd, f"{name}.bn2", F.conv2d(y, sd[f"{name}.conv2.weight"], padding=1))
    if f"{name}.downsample.0.weight" in sd:
        x = _bn(sd, f"{name}.downsample.1", F.conv2d(x, sd[f"{name}.downsample.0.weight"], stride=stride))
    return F.relu(y + x)


@torch.no_grad()
def resnet_features(sd: dict, images):
    """ResNet state_dict (torchvision names, no prefix), images (N, 3, H, W) -> pooled features (N, D)."""
    x = F.relu(_bn(sd, "bn1", F.conv2d(images, sd["conv1.weight"], stride=2, padding=3)))
    x = F.max_pool2d(x, 3, stride=2, padding=1)
    for stage in range(1, 5):
        depth = 1 + max(int(k.split(".")[1]) for k in sd if k.startswith(f"layer{stage}."))
        for index in range(depth):
            x = _block(sd, f"layer{stage}.{index}", x, 2 if stage > 1 and index == 0 else 1)
    return x.mean(dim=(2, 3))


@torch.no_grad()
def head_outputs(sd: dict, feats) -> dict:
    """BaselineEstimator state_dict, feats (N, D) -> dict cls_azi, cls_ele, cls_inp, reg_azi, reg_ele, reg_inp."""
    x, index = feats, 0
    while f"compress.{index}.weight" in sd:  # Linear at 3k, BatchNorm1d at 3k+1, ReLU at 3k+2
        x = F.linear(x, sd[f"compress.{index}.weight"], sd[f"compress.{index}.bias"])
        x = F.relu(_bn(sd, f"compress.{index + 1}", x))
        index += 3
    names = [f"{kind}_{angle}" for kind in ("cls", "reg") for angle in ("azi", "ele", "inp")]
    return {name: F.linear(x, sd[f"fc_{name}.weight"], sd[f"fc_{name}.bias"]) for name in names}
