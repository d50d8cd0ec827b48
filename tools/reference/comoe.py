"""CoMoE and FusionModule, as the CoBEVMoE authors released them (docs/numerics.md section 6).

Written from the specification. Attribute names are chosen so the state_dict keys are the
official ones: `comoe.mlplist.{k}.fc1/fc2`, `comoe.moe.gate`, `comoe.kernel_generator.deconv`,
`fusion_module.se.{1,3}`, `fusion_module.conv`, `fusion_module.bn`.

Inputs everywhere: `warped` [L, C, H, W] (the STTF output, padded slots zero), `cav_mask` [L]
(1 real, 0 padded) and `f_c` [C, H, W] (SwapFusion's output).
"""
import torch
import torch.nn.functional as F
from torch import nn

POOL_TYPES = ("dynamic", "static")
PADDING_MODES = ("reflect", "constant", "replicate", "circular")


def pooled_shape(cfg, channels, height, width):
    """The per-slot pooled shape (c, y, x) a `comoe` config gives maps of that size, or None when
    the pooling window does not fit. `dynamic` pools C, H and W jointly with a cubic window (no
    padding, floor); `static` pools H and W of every channel to p x p."""
    p = cfg["pool_kernel_size"]
    if cfg["pool_type"] == "static":
        return (channels, p, p) if p >= 1 else None
    s = cfg["pool_stride"]
    dims = tuple((n - p) // s + 1 if n >= p else 0 for n in (channels, height, width))
    return dims if p >= 1 and s >= 1 and min(dims) > 0 else None


def flattened_pool_size(cfg, channels, height, width):
    shape = pooled_shape(cfg, channels, height, width)
    return 0 if shape is None else shape[0] * shape[1] * shape[2]


class SlotMLP(nn.Module):
    """fc2(ReLU(fc1(z))): the latent code of one slot."""

    def __init__(self, input_dim, hidden_dim, latent_dim):
        super().__init__()
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, latent_dim)

    def forward(self, z):
        return self.fc2(torch.relu(self.fc1(z)))


class KernelGenerator(nn.Module):
    """A ConvTranspose2d(latent, C*C, k) applied to a 1x1 map: the latent becomes a C x C x k x k
    conv kernel (output channel o, input channel i at deconv channel o*C + i)."""

    def __init__(self, latent_dim, channels, kernel_size):
        super().__init__()
        self.channels = channels
        self.kernel_size = kernel_size
        self.deconv = nn.ConvTranspose2d(latent_dim, channels * channels, kernel_size, stride=1, padding=0)

    def forward(self, h):
        """h [K, latent] -> [K, C, C, k, k]."""
        c, k = self.channels, self.kernel_size
        return self.deconv(h[:, :, None, None]).reshape(h.shape[0], c, c, k, k)


class Gate(nn.Module):
    """The gate Linear(C, L) on the spatial mean of F_c; padded slots' logits are replaced by
    mask_fill_value before the one softmax over all L slots."""

    def __init__(self, channels, slots, mask_fill_value):
        super().__init__()
        self.mask_fill_value = mask_fill_value
        self.gate = nn.Linear(channels, slots)

    def forward(self, f_c, cav_mask):
        g = self.gate(f_c.mean(dim=(1, 2)))
        m = cav_mask.to(g.dtype)
        return torch.softmax(g * m + (1 - m) * self.mask_fill_value, dim=0)


class CoMoE(nn.Module):
    def __init__(self, cfg, slots):
        super().__init__()
        if cfg["kernel_size"] % 2 != 1:
            raise ValueError(f"comoe.kernel_size must be odd, got {cfg['kernel_size']}")
        if cfg["pool_type"] not in POOL_TYPES:
            raise ValueError(f"comoe.pool_type must be one of {POOL_TYPES}, got {cfg['pool_type']!r}")
        if cfg["padding_mode"] not in PADDING_MODES:
            raise ValueError(f"comoe.padding_mode must be one of {PADDING_MODES}, got {cfg['padding_mode']!r}")
        self.cfg = dict(cfg)
        c = cfg["feature_dim"]
        self.mlplist = nn.ModuleList([SlotMLP(cfg["mlp_input_dim"], cfg["mlp_hidden_dim"], cfg["latent_dim"])
                                      for _ in range(slots)])
        self.moe = Gate(c, slots, cfg["mask_fill_value"])
        self.kernel_generator = KernelGenerator(cfg["latent_dim"], c, cfg["kernel_size"])

    def pool(self, warped):
        """[L, C, H, W] -> [L, mlp_input_dim], flattened in (c, y, x) order."""
        cfg = self.cfg
        p = cfg["pool_kernel_size"]
        if cfg["pool_type"] == "static":
            pooled = F.adaptive_avg_pool2d(warped, (p, p))
        else:
            # avg_pool3d over a 5-D input reads the slot axis as channels, so the window covers
            # channels, rows and columns of one slot together.
            pooled = F.avg_pool3d(warped[None], kernel_size=p, stride=cfg["pool_stride"])[0]
        z = pooled.flatten(1)
        if z.shape[1] != cfg["mlp_input_dim"]:
            raise ValueError(f"pooled size {z.shape[1]} differs from mlp_input_dim {cfg['mlp_input_dim']}")
        return z

    def latents(self, warped):
        z = self.pool(warped)
        return torch.stack([mlp(z[k]) for k, mlp in enumerate(self.mlplist)])

    def padded(self, f_c):
        p = self.cfg["kernel_size"] // 2
        return F.pad(f_c[None], (p, p, p, p), mode=self.cfg["padding_mode"])

    def forward(self, warped, cav_mask, f_c):
        """Every expert of every slot (padded ones included), the gate and F_res."""
        h = self.latents(warped)                        # [L, latent]
        kernels = self.kernel_generator(h)              # [L, C, C, k, k]
        x = self.padded(f_c)
        experts_all = torch.stack([F.conv2d(x, w)[0] for w in kernels])  # [L, C, H, W]
        gate = self.moe(f_c, cav_mask)                  # [L]
        f_moe = (gate[:, None, None, None] * experts_all).sum(dim=0)
        if self.cfg["use_residual"]:
            f_res = f_c + self.cfg["residual_weight"] * f_moe
        else:
            f_res = f_moe
        return {"latents": h, "gate": gate, "experts_all": experts_all, "f_moe": f_moe, "f_res": f_res}


class FusionModule(nn.Module):
    """Squeeze-excitation over the L slot maps and F_res (one weight per map), then a 1x1 conv,
    BatchNorm (eval) and ReLU."""

    def __init__(self, cfg, slots):
        super().__init__()
        maps = slots + 1
        wide = maps * cfg["in_channels"]
        hidden = wide // cfg["attention_reduction"]
        self.maps = maps
        self.se = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(wide, hidden, 1), nn.ReLU(),
                                nn.Conv2d(hidden, maps, 1), nn.Sigmoid())
        self.conv = nn.Conv2d(wide, cfg["out_channels"], 1)
        self.bn = nn.BatchNorm2d(cfg["out_channels"])

    def forward(self, warped, f_res):
        """warped [L, C, H, W], f_res [C, H, W] -> (fused [out, H, W], weights [L + 1])."""
        stack = torch.cat([warped, f_res[None]])         # [L + 1, C, H, W]
        n, c, h, w = stack.shape
        s = stack.reshape(1, n * c, h, w)
        v = self.se(s).reshape(n)
        scaled = (stack * v[:, None, None, None]).reshape(1, n * c, h, w)
        return torch.relu(self.bn(self.conv(scaled)))[0], v


def comoe_fusion(comoe, fusion_module, warped, cav_mask, f_c, diagnostics=True):
    """CoMoE then FusionModule: the dict of every stage (docs/numerics.md section 6)."""
    out = comoe(warped, cav_mask, f_c)
    fused, v = fusion_module(warped, out["f_res"])
    out["se_weights"] = v
    out["fused"] = fused
    real = [k for k in range(len(cav_mask)) if cav_mask[k] != 0]
    out["experts"] = out["experts_all"][real]
    if diagnostics:
        out["pcd"] = pcd(out["experts"])
        out["deml"] = deml(out["experts_all"], f_c, cav_mask)
    return out


def pcd(experts, eps=1e-8):
    """The paper's diversity: 1 - mean over pairs i<j of cos(mean_hw E_i, mean_hw E_j), over the
    real experts given; 0 with fewer than two."""
    v = experts.mean(dim=(2, 3))
    k = v.shape[0]
    if k < 2:
        return torch.zeros((), dtype=experts.dtype)
    sims = []
    for i in range(k):
        for j in range(i + 1, k):
            denom = torch.clamp(v[i].norm() * v[j].norm(), min=eps)
            sims.append((v[i] * v[j]).sum() / denom)
    return 1 - torch.stack(sims).mean()


def deml(experts_all, f_c, cav_mask, margin=0.5, neg_weight=1.0):
    """The released expert loss. Distances are means over the C*H*W values; the hard negative
    of an expert is the nearest OTHER expert among all L slots (padded ones too); the sums run
    over the real slots and are divided by their count plus 1e-6."""
    n = experts_all.shape[0]
    flat = experts_all.reshape(n, -1)
    target = f_c.reshape(-1)
    d_pos = ((flat - target) ** 2).mean(dim=1)
    d_pair = ((flat[:, None, :] - flat[None, :, :]) ** 2).mean(dim=2)
    d_pair = d_pair.masked_fill(torch.eye(n, dtype=torch.bool), float("inf"))
    d_neg = d_pair.min(dim=1).values
    m = cav_mask.to(flat.dtype)
    hinge = torch.relu(d_pos - d_neg + margin) * m
    count = m.sum() + 1e-6
    return (d_pos * m).sum() / count + neg_weight * hinge.sum() / count
