"""Dynamic Mixture-of-Experts fusion (REFERENCE.md section 6, our reading of the paper)."""
import torch
import torch.nn.functional as F
from torch import nn


class KernelGenerator(nn.Module):
    """z_k (C) -> h_k = MLP(z_k) (latent) -> W_k = deconv(h_k on a 1x1 map) reshaped to (C, C, 3, 3)."""

    def __init__(self, channels, latent):
        super().__init__()
        self.channels = channels
        self.mlp = nn.Sequential(nn.Linear(channels, latent), nn.ReLU(), nn.Linear(latent, latent))
        self.deconv = nn.ConvTranspose2d(latent, channels * channels, kernel_size=3, stride=1, padding=0)

    def latent(self, z):
        return self.mlp(z)

    def kernels(self, h):
        """h [K, latent] -> [K, C, C, 3, 3]."""
        c = self.channels
        return self.deconv(h[:, :, None, None]).reshape(-1, c, c, 3, 3)


class ChannelAttention(nn.Module):
    def __init__(self, channels, reduction=16):
        super().__init__()
        hidden = max(channels // reduction, 1)
        self.fc = nn.Sequential(nn.Linear(channels, hidden), nn.ReLU(), nn.Linear(hidden, channels), nn.Sigmoid())

    def forward(self, x):
        return x * self.fc(x.mean(dim=(1, 2)))[:, None, None]


class DMoE(nn.Module):
    def __init__(self, channels, slots, latent, channel_attention, norm):
        super().__init__()
        self.kernel_generator = KernelGenerator(channels, latent)
        self.gate = nn.Linear(channels, slots)
        self.channel_attention = ChannelAttention(channels) if channel_attention else None
        self.norm = nn.BatchNorm2d(channels) if norm else None

    def gate_weights(self, f_c, cav_mask):
        """The paper's literal masked double softmax: a = softmax(g), then softmax over real slots."""
        a = self.gate(f_c.mean(dim=(1, 2))).softmax(dim=-1)
        return a.masked_fill(cav_mask == 0, float("-inf")).softmax(dim=-1)

    def forward(self, warped, cav_mask, f_c, diagnostics=True):
        """warped [L, C, H, W], cav_mask [L], f_c [C, H, W]. Returns a dict of every stage."""
        z = warped.mean(dim=(2, 3))                      # z_k, [L, C]
        h = self.kernel_generator.latent(z)              # h_k, [L, latent]
        gate = self.gate_weights(f_c, cav_mask)          # a~, [L]
        real = [k for k in range(len(cav_mask)) if cav_mask[k] != 0]
        kernels = self.kernel_generator.kernels(h[real])  # W_k of the real experts
        experts = torch.stack([F.conv2d(f_c[None], w, padding=1)[0] for w in kernels])  # E_k
        f_moe = (gate[real][:, None, None, None] * experts).sum(dim=0)
        fused = f_c + f_moe                               # F_res
        out = {"gate": gate, "experts": experts, "f_moe": f_moe, "f_res": fused}
        if self.channel_attention is not None:
            fused = self.channel_attention(fused)
        if self.norm is not None:
            fused = self.norm(fused[None])[0]
        out["fused"] = fused
        if diagnostics:
            out["pcd"] = pcd(experts)
            out["deml"] = deml(experts, f_c)
        return out


def pcd(experts):
    """1 - mean over pairs i<j of cos(mean_hw E_i, mean_hw E_j); 0 with fewer than two experts."""
    v = experts.mean(dim=(2, 3))
    k = len(v)
    if k < 2:
        return torch.zeros((), dtype=experts.dtype)
    sims = [F.cosine_similarity(v[i], v[j], dim=0, eps=1e-8) for i in range(k) for j in range(i + 1, k)]
    return 1 - torch.stack(sims).mean()


def deml(experts, f_c, margin=0.5, beta=1.0):
    """mean_k (d_pos + beta * max(0, d_pos - d_neg + m)); d_neg is taken as +inf for one expert."""
    d = f_c.numel()
    k = len(experts)
    terms = []
    for i in range(k):
        d_pos = ((experts[i] - f_c) ** 2).sum() / d
        others = [((experts[i] - experts[j]) ** 2).sum() / d for j in range(k) if j != i]
        hinge = torch.clamp(d_pos - torch.stack(others).min() + margin, min=0) if others else 0.0
        terms.append(d_pos + beta * hinge)
    return torch.stack(terms).mean()
