"""The PoseContrast viewpoint head: MLP 800-400-200 (Linear + BatchNorm1d + ReLU) and six linear outputs.

Keys follow the reference BaselineEstimator state_dict: `compress.0/.3/.6` are the Linear layers,
`compress.1/.4/.7` their BatchNorm1d, then `fc_cls_{azi,ele,inp}` (bin scores) and `fc_reg_{azi,ele,inp}`
(in-bin offsets, in units of one bin).
"""

import jax

from pcjax import nn
from pcjax.pose import NUM_BINS

HIDDEN = (800, 400, 200)
ANGLES = ("azi", "ele", "inp")
OUTPUTS = tuple(f"{kind}_{angle}" for kind in ("cls", "reg") for angle in ANGLES)


def init(key, in_features: int = 2048):
    """Random head with torch's default Linear init and BN weight 1 / bias 0. Returns (params, state)."""
    keys = jax.random.split(key, len(HIDDEN) + len(OUTPUTS))
    params, state = {"compress": {}}, {"compress": {}}
    width = in_features
    for layer, out in enumerate(HIDDEN):
        lin, bn = str(3 * layer), str(3 * layer + 1)
        params["compress"][lin], _ = nn.linear_init(keys[layer], width, out)
        params["compress"][bn], state["compress"][bn] = nn.batch_norm_init(out)
        width = out
    for k, name in zip(keys[len(HIDDEN) :], OUTPUTS, strict=True):
        params[f"fc_{name}"], _ = nn.linear_init(k, width, NUM_BINS[name[-3:]])
    return params, state


def apply(params, state, x, *, train: bool = False, axis_name=None):
    """x: (N, in_features) -> (dict cls_azi (N,24), cls_ele (N,12), cls_inp (N,24), reg_* same shapes; new_state)."""
    compress = params["compress"]
    new_compress = {}
    for lin in sorted((k for k in compress if compress[k]["weight"].ndim == 2), key=int):
        bn = str(int(lin) + 1)
        x = nn.linear(compress[lin], x)
        x, new_compress[bn] = nn.batch_norm(compress[bn], state["compress"][bn], x, train=train, axis_name=axis_name)
        x = nn.relu(x)
    outputs = {name: nn.linear(params[f"fc_{name}"], x) for name in OUTPUTS}
    return outputs, {"compress": new_compress}
