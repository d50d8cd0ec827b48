"""NaiveDecoder and the segmentation heads (docs/numerics.md section 5), official key layout."""
import torch.nn.functional as F
from torch import nn


class NaiveDecoder(nn.Module):
    """Stages from deep to shallow; per stage 6 modules: conv, BN, ReLU, conv, BN, ReLU, so the
    convs sit at decoder.{0,3,6,...} and the BatchNorms at decoder.{1,4,7,...}."""

    def __init__(self, input_dim, num_ch_dec):
        super().__init__()
        mods = []
        c_in = input_dim
        for c_out in reversed(num_ch_dec):
            mods += [nn.Conv2d(c_in, c_out, 3, 1, 1), nn.BatchNorm2d(c_out), nn.ReLU(),
                     nn.Conv2d(c_out, c_out, 3, 1, 1), nn.BatchNorm2d(c_out), nn.ReLU()]
            c_in = c_out
        self.decoder = nn.ModuleList(mods)

    def forward(self, x):
        """x [1, C, H, W] -> [1, C_last, H * 2^stages, W * 2^stages]."""
        for s in range(len(self.decoder) // 6):
            conv0, bn0, relu0, conv1, bn1, relu1 = self.decoder[6 * s:6 * s + 6]
            x = relu0(bn0(conv0(x)))
            x = F.interpolate(x, scale_factor=2, mode="nearest")
            x = relu1(bn1(conv1(x)))
        return x


class BevSegHead(nn.Module):
    """As the official head: 'dynamic' and 'static' make one head (the dynamic build also holds an
    unused static head); 'both' is our CoBEVMoE model with its own class count per head."""

    def __init__(self, target, input_dim, output_class, static_class=None):
        super().__init__()
        self.target = target
        static_class = static_class or output_class
        if target == "static":
            self.static_head = nn.Conv2d(input_dim, output_class, 3, padding=1)
        else:
            self.dynamic_head = nn.Conv2d(input_dim, output_class, 3, padding=1)
            self.static_head = nn.Conv2d(input_dim, static_class if target == "both" else output_class, 3, padding=1)

    def forward(self, x):
        out = {}
        if self.target in ("dynamic", "both"):
            out["dynamic"] = self.dynamic_head(x)
        if self.target in ("static", "both"):
            out["static"] = self.static_head(x)
        return out
