"""Deterministic random weights and the safetensors files they go into."""
import json

import torch
from scene import write_safetensors

from .lidar import LidarCoBEVMoE
from .model import CoBEVMoE


def model_for(cfg):
    """The LiDAR model for a config with a `lidar` section, else the camera / BEV one."""
    return (LidarCoBEVMoE if "lidar" in cfg else CoBEVMoE)(cfg)


def seeded_model(cfg, seed):
    """A model with seeded weights where nothing is an identity by accident: biases, norm
    affines and BatchNorm statistics (the decoder's, FusionModule's, the LiDAR encoder's and
    backbone's) all non-trivial; convs (FusionModule's 1x1 convs included) He-uniform, so the
    input reaches the logits."""
    torch.manual_seed(seed)
    model = model_for(cfg)
    g = torch.Generator().manual_seed(seed + 1)
    u = lambda t, lo, hi: t.copy_(torch.rand(t.shape, generator=g, dtype=t.dtype) * (hi - lo) + lo)
    with torch.no_grad():
        for name, mod in model.named_modules():
            if isinstance(mod, (torch.nn.LayerNorm, torch.nn.BatchNorm2d, torch.nn.BatchNorm1d)):
                u(mod.weight, 0.7, 1.3)
                u(mod.bias, -0.2, 0.2)
            if isinstance(mod, (torch.nn.BatchNorm2d, torch.nn.BatchNorm1d)):
                u(mod.running_mean, -0.2, 0.2)
                u(mod.running_var, 0.6, 1.4)
            if isinstance(mod, (torch.nn.Linear, torch.nn.Conv2d, torch.nn.ConvTranspose2d)) and mod.bias is not None:
                u(mod.bias, -0.1, 0.1)
            if isinstance(mod, torch.nn.Conv2d):
                # He-uniform, so activations keep their scale through the ReLU stack and the
                # heads' class maps vary over the map instead of following their biases.
                fan_in = mod.weight[0].numel()
                a = (6.0 / fan_in) ** 0.5
                u(mod.weight, -a, a)
            if isinstance(mod, torch.nn.Linear) and name.startswith("comoe."):
                # The per-slot MLPs and the gate He-uniform as well, so each slot's latent
                # follows its pooled map (not only its MLP's biases) and the gate's logits
                # spread beyond a near-uniform softmax.
                a = (6.0 / mod.weight.shape[1]) ** 0.5
                u(mod.weight, -a, a)
            if name.endswith("deconv"):
                # Generated kernels at the scale of a trained k x k conv (std ~ 1/sqrt(k k C)), and
                # driven by the latent rather than the shared bias, so experts differ. The bound
                # would give that scale for latents of unit size; the seeded MLPs give latents of
                # std 0.1 to 1, hence the factor 3 (experts then of the order of F_c).
                latent, cc, taps = mod.weight.shape[0], mod.weight.shape[1], mod.weight[0, 0].numel()
                a = 3.0 * (3.0 / (latent * taps * cc ** 0.5)) ** 0.5
                u(mod.weight, -a, a)
                u(mod.bias, -0.1 * a, 0.1 * a)
    return model.eval()


def state_for_export(model, dtype):
    """The state_dict as stored: floats in `dtype`, integer buffers as they are; BatchNorm's
    num_batches_tracked is training bookkeeping and not exported."""
    out = {}
    for k, v in model.state_dict().items():
        if k.endswith("num_batches_tracked"):
            continue
        out[k] = (v.to(dtype) if v.is_floating_point() else v).contiguous()
    return out


def save_model(model, cfg, path, dtype=torch.float32):
    write_safetensors(path, state_for_export(model, dtype), {"config": json.dumps(cfg, sort_keys=True)})


def load_rounded(model, dtype):
    """Round the model's float weights through `dtype` (what a file of that dtype holds)."""
    with torch.no_grad():
        for v in model.state_dict().values():
            if v.is_floating_point():
                v.copy_(v.to(dtype).to(v.dtype))
    return model
