"""ResNet-18/34/50/101 encoders in the torchvision layout (no fc), as pure functions.

Params and state are nested dicts keyed like the torchvision state_dict
(`params["layer1"]["0"]["conv1"]["weight"]`, HWIO kernels). The architecture is read off the
pytree (block type from the keys, depth from the number of blocks), never passed as a string to apply.
"""

import jax

from pcjax import nn
from pcjax.backbones import Backbone

ARCHS = {
    "resnet18": ("basic", (2, 2, 2, 2)),
    "resnet34": ("basic", (3, 4, 6, 3)),
    "resnet50": ("bottleneck", (3, 4, 6, 3)),
    "resnet101": ("bottleneck", (3, 4, 23, 3)),
}
EXPANSION = {"basic": 1, "bottleneck": 4}
STAGES = ("layer1", "layer2", "layer3", "layer4")
# conv name -> the BatchNorm after it, in the torchvision layout (downsample: "0" conv, "1" BN); for pcjax.fold
BN_AFTER = {"conv1": "bn1", "conv2": "bn2", "conv3": "bn3", "0": "1"}


def feature_dim(arch: str) -> int:
    """Width of the pooled feature: 512 for resnet18/34, 2048 for resnet50/101."""
    return 512 * EXPANSION[_arch_spec(arch)[0]]


def _arch_spec(arch: str):
    if arch not in ARCHS:
        raise ValueError(f"unknown architecture {arch!r}; expected one of {sorted(ARCHS)}")
    return ARCHS[arch]


def _conv_bn_init(key, name_conv, name_bn, cin, cout, k, params, state):
    params[name_conv], _ = nn.conv2d_init(key, cin, cout, k)
    params[name_bn], state[name_bn] = nn.batch_norm_init(cout)


def _block_init(key, block: str, cin: int, planes: int, stride: int):
    """One BasicBlock or Bottleneck; a downsample branch when the shape changes. Returns (params, state)."""
    keys = jax.random.split(key, 4)
    params, state = {}, {}
    cout = planes * EXPANSION[block]
    if block == "basic":
        _conv_bn_init(keys[0], "conv1", "bn1", cin, planes, 3, params, state)
        _conv_bn_init(keys[1], "conv2", "bn2", planes, planes, 3, params, state)
    else:
        _conv_bn_init(keys[0], "conv1", "bn1", cin, planes, 1, params, state)
        _conv_bn_init(keys[1], "conv2", "bn2", planes, planes, 3, params, state)
        _conv_bn_init(keys[2], "conv3", "bn3", planes, cout, 1, params, state)
    if stride != 1 or cin != cout:
        params["downsample"], state["downsample"] = {}, {}
        _conv_bn_init(keys[3], "0", "1", cin, cout, 1, params["downsample"], state["downsample"])
    return params, state


def init(key, arch: str = "resnet50"):
    """Random ResNet, reference init: conv ~ N(0, sqrt(2/(k*k*out))), BN weight 1, bias 0. Returns (params, state)."""
    block, depths = _arch_spec(arch)
    key, stem_key = jax.random.split(key)
    params, state = {}, {}
    _conv_bn_init(stem_key, "conv1", "bn1", 3, 64, 7, params, state)
    cin = 64
    for stage, (name, depth) in enumerate(zip(STAGES, depths, strict=True)):
        planes = 64 * 2**stage
        params[name], state[name] = {}, {}
        for b in range(depth):
            key, bkey = jax.random.split(key)
            stride = 2 if (b == 0 and stage > 0) else 1
            params[name][str(b)], state[name][str(b)] = _block_init(bkey, block, cin, planes, stride)
            cin = planes * EXPANSION[block]
    return params, state


def arch_of(params) -> str:
    """Name of the architecture a params tree holds (resnet18/34/50/101). KeyError for a tree with no block
    layer1.0; ValueError naming the block type and stage depths (a stage absent: 0) when no architecture has them."""
    block = "bottleneck" if "conv3" in params["layer1"]["0"] else "basic"
    depths = tuple(len(params.get(name, {})) for name in STAGES)
    for name, spec in ARCHS.items():
        if spec == (block, depths):
            return name
    known = "; ".join(f"{name} ({kind} blocks {stages})" for name, (kind, stages) in ARCHS.items())
    raise ValueError(f"a ResNet of {block} blocks {depths}, none of {known}")


def _conv_bn(params, state, new_state, x, conv, bn, *, stride, padding, train, axis_name):
    y = nn.conv2d(x, params[conv]["weight"], stride=stride, padding=padding)
    if bn not in params:  # batch norm folded into the conv (pcjax.fold): eval only
        return y + params[conv]["bias"].astype(y.dtype)
    y, new_state[bn] = nn.batch_norm(params[bn], state[bn], y, train=train, axis_name=axis_name)
    return y


def _block_apply(params, state, x, *, stride: int, train: bool, axis_name):
    """Residual block; the stride sits on the 3x3 conv (torchvision / MoCo Bottleneck). Returns (y, new_state)."""
    new_state = {}
    kw = dict(train=train, axis_name=axis_name)
    if "conv3" in params:
        y = nn.relu(_conv_bn(params, state, new_state, x, "conv1", "bn1", stride=1, padding=0, **kw))
        y = nn.relu(_conv_bn(params, state, new_state, y, "conv2", "bn2", stride=stride, padding=1, **kw))
        y = _conv_bn(params, state, new_state, y, "conv3", "bn3", stride=1, padding=0, **kw)
    else:
        y = nn.relu(_conv_bn(params, state, new_state, x, "conv1", "bn1", stride=stride, padding=1, **kw))
        y = _conv_bn(params, state, new_state, y, "conv2", "bn2", stride=1, padding=1, **kw)
    shortcut = x
    if "downsample" in params:
        new_state["downsample"] = {}
        shortcut = _conv_bn(
            params["downsample"],
            state["downsample"],
            new_state["downsample"],
            x,
            "0",
            "1",
            stride=stride,
            padding=0,
            **kw,
        )
    return nn.relu(y + shortcut), new_state


def apply(params, state, x, *, train: bool = False, axis_name=None):
    """x: (N, H, W, 3) normalised images -> (features (N, 512 or 2048), new_state)."""
    new_state = {}
    y = _conv_bn(params, state, new_state, x, "conv1", "bn1", stride=2, padding=3, train=train, axis_name=axis_name)
    y = nn.max_pool_3x3_s2(nn.relu(y))
    for stage, name in enumerate(STAGES):
        new_state[name] = {}
        for b in sorted(params[name], key=int):
            stride = 2 if (b == "0" and stage > 0) else 1
            y, new_state[name][b] = _block_apply(
                params[name][b], state[name][b], y, stride=stride, train=train, axis_name=axis_name
            )
    return nn.global_avg_pool(y), new_state


BACKBONE = Backbone(init=init, apply=apply, feature_dim=feature_dim, arch_of=arch_of, bn_after=BN_AFTER)
