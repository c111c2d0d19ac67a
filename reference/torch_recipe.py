"""PyTorch version of the PoseContrast training recipe (the reference train.py semantics), written from the paper
and docs/conventions.md independently of pcjax: the comparison side of tests/test_train_step.py and of
benchmarks/workloads.py.

Bins and angle loss in the reference's bin coordinates, PoseNCE with float64 rotations (exact 0 distance on the
diagonal), torch Adam with weight_decay, batch norm in train mode for both encoder passes (the positives' pass
updates the running statistics a second time). Images NHWC numpy on the way in, as the JAX side.
"""

import math

import numpy as np
import torch
import torch.nn.functional as F

from pcjax import model


def torch_bin_coordinates(angles):
    """(N, 3) dataset degrees -> bin coordinates a' = 360 - a mod 360, e' = e + 90, i' = i + 180 mod 360."""
    a, e, i = angles[:, 0], angles[:, 1], angles[:, 2]
    return torch.stack([torch.remainder(360.0 - a, 360.0), e + 90.0, torch.remainder(i + 180.0, 360.0)], 1)


def torch_angle_loss(outputs, angles):
    """Sum of the three bin cross-entropies + SmoothL1(5·offset in the true bin, 5·true offset) over N x 3."""
    coords = torch_bin_coordinates(angles)
    bins = torch.div(coords, 15.0, rounding_mode="floor").long()
    target = torch.remainder(coords, 15.0) / 15.0
    rows = torch.arange(angles.shape[0], device=angles.device)
    loss, predicted = 0.0, []
    for column, name in enumerate(("azi", "ele", "inp")):
        loss = loss + F.cross_entropy(outputs[f"cls_{name}"], bins[:, column])
        predicted.append(outputs[f"reg_{name}"][rows, bins[:, column]])
    return loss + F.smooth_l1_loss(5.0 * torch.stack(predicted, 1), 5.0 * target)


def torch_rotations(angles):
    """(N, 3) degrees -> (N, 3, 3) float64 R = Rz(i) Rx(e - 90°) Rz(-a)."""
    a, e, i = torch.deg2rad(angles.double()).unbind(1)

    def rz(t):
        c, s, z, o = torch.cos(t), torch.sin(t), torch.zeros_like(t), torch.ones_like(t)
        return torch.stack([c, -s, z, s, c, z, z, z, o], 1).reshape(-1, 3, 3)

    def rx(t):
        c, s, z, o = torch.cos(t), torch.sin(t), torch.zeros_like(t), torch.ones_like(t)
        return torch.stack([o, z, z, z, c, -s, z, s, c], 1).reshape(-1, 3, 3)

    return rz(i) @ rx(e - math.pi / 2) @ rz(-a)


def torch_pose_nce(query, positive, angles, tau):
    """Linear-weighted PoseNCE; distance = geodesic angle / π from float64 matrices via atan2 (0 on the diagonal)."""
    q, p = F.normalize(query, dim=-1), F.normalize(positive, dim=-1)
    r = torch_rotations(angles)
    m = torch.einsum("iab,kac->ikbc", r, r)
    skew = torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    dist = (torch.atan2(skew.norm(dim=-1), trace - 1.0) / math.pi).float()
    pos = torch.exp((q * p).sum(-1) / tau)
    neg = (torch.exp(q @ q.T / tau) * dist).sum(-1)
    return (-torch.log(pos / (pos + neg))).mean()


def torch_acc30(outputs, angles):
    """Fraction of predictions (argmax bin + offset) within 30° of the labels."""
    coords = torch.stack(
        [
            (outputs[f"cls_{n}"].argmax(1) + outputs[f"reg_{n}"].gather(1, outputs[f"cls_{n}"].argmax(1, True))[:, 0])
            * 15.0
            for n in ("azi", "ele", "inp")
        ],
        1,
    )
    pred = torch.stack([360.0 - coords[:, 0], coords[:, 1] - 90.0, coords[:, 2] - 180.0], 1)
    r = torch_rotations(pred).transpose(1, 2) @ torch_rotations(angles)
    trace = r.diagonal(dim1=1, dim2=2).sum(-1)
    err = torch.rad2deg(torch.arccos(((trace - 1) / 2).clamp(-1, 1)))
    return (err <= 30.0).double().mean().item()


def torch_batch(batch, device="cpu"):
    """Step batch of numpy NHWC arrays ("views" (V, B, S, S, 3), "angles" (V, B, 3), "positive") -> torch NCHW."""
    nchw = lambda x: torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2))).to(device)
    views = batch["views"]
    return {
        "views": nchw(views.reshape(-1, *views.shape[2:])),
        "angles": torch.from_numpy(batch["angles"].reshape(-1, 3)).to(device),
        "positive": nchw(batch["positive"]),
    }


def torch_step(encoder, head, optimizers, batch, *, kappa=1.0, tau=0.5, frozen=False, bf16=False):
    """One reference step on a `torch_batch`; returns (loss, acc30, total gradient norm). bf16: the encoder and head
    run under torch's CPU bfloat16 autocast, their outputs widened to float32 before the losses (as pcjax's
    precision "bf16" does); the gradients stay on the parameters' .grad."""
    angles, b = batch["angles"], batch["positive"].shape[0]
    encoder.train(not frozen)
    head.train()

    def network(forward, images):
        if not bf16:
            return forward(images)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = forward(images)
        return out.float() if torch.is_tensor(out) else {k: v.float() for k, v in out.items()}

    feats = network(encoder.features, batch["views"])
    outputs = network(head, feats)
    loss = torch_angle_loss(outputs, angles)
    if kappa:
        feats_pos = network(encoder.features, batch["positive"])
        loss = loss + kappa * torch_pose_nce(feats[:b], feats_pos, angles[:b], tau)
    for opt in optimizers:
        opt.zero_grad()
    loss.backward()
    grads = [p.grad for m in (encoder, head) for p in m.parameters() if p.grad is not None]
    grad_norm = torch.sqrt(sum((g.double() ** 2).sum() for g in grads)).item()
    for opt in optimizers:
        opt.step()
    return loss.item(), torch_acc30(outputs, angles), grad_norm


def torch_to_tree(module):
    """torch module -> (params, state) nested dicts in JAX layout (HWIO kernels, (in, out) linear weights)."""
    flat_params, flat_state = {}, {}
    for key, tensor in module.state_dict().items():
        if key.startswith("fc."):
            continue
        value = tensor.detach().numpy().copy()
        value = value.transpose(2, 3, 1, 0) if value.ndim == 4 else value.T if value.ndim == 2 else value
        if key.endswith(("running_mean", "running_var", "num_batches_tracked")):
            flat_state[key] = value.astype(np.int32) if key.endswith("num_batches_tracked") else value
        else:
            flat_params[key] = value
    return model.unflatten(flat_params), model.unflatten(flat_state)


def torch_trees(encoder, head):
    """(params, state) of the torch encoder + head in the JAX model's layout."""
    (enc_p, enc_s), (head_p, head_s) = torch_to_tree(encoder), torch_to_tree(head)
    return {"encoder": enc_p, "head": head_p}, {"encoder": enc_s, "head": head_s}
