"""CoBEVT's NaiveCompressor (docs/numerics.md section 11), official key layout
`naive_compressor.{encoder,decoder}.{k}`: each agent's map C -> C / ratio -> C before the warp."""
from torch import nn

# The compressor's BatchNorms are built with eps 1e-3 (and momentum 0.01, inert at inference),
# not torch's default 1e-5.
BN_EPS = 1e-3


def conv_bn_relu(c_in, c_out):
    return [nn.Conv2d(c_in, c_out, 3, 1, 1), nn.BatchNorm2d(c_out, eps=BN_EPS, momentum=0.01), nn.ReLU()]


class NaiveCompressor(nn.Module):
    """encoder: conv 3x3 (C -> C/r), BN, ReLU (modules 0, 1, 2); decoder: conv 3x3 (C/r -> C),
    BN, ReLU, conv 3x3 (C -> C), BN, ReLU (modules 0..5)."""

    def __init__(self, channels, ratio):
        super().__init__()
        if ratio <= 0 or channels % ratio:
            raise ValueError(f"compression {ratio} must divide the {channels} channels")
        small = channels // ratio
        self.encoder = nn.Sequential(*conv_bn_relu(channels, small))
        self.decoder = nn.Sequential(*conv_bn_relu(small, channels), *conv_bn_relu(channels, channels))

    def forward(self, x):
        """x [N, C, H, W] -> (compressed [N, C/r, H, W], restored [N, C, H, W])."""
        code = self.encoder(x)
        return code, self.decoder(code)
