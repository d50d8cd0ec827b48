"""SwapFusion (docs/numerics.md section 4) with the official module names, so the state_dict keys are
`layers.{j}.{window,grid}_{attention,ffd}.*` and `mlp_head.{2,3}.*`."""
import torch
from torch import nn


class PreNormResidual(nn.Module):
    def __init__(self, dim, fn):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.fn = fn

    def forward(self, x, **kw):
        return x + self.fn(self.norm(x), **kw)


class FeedForward(nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        # indices 0 and 3 hold the weights, as in the official module (GELU, Dropout between)
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(0.0),
                                 nn.Linear(hidden, dim), nn.Dropout(0.0))

    def forward(self, x):
        return self.net(x)


def relative_position_index(agents, ws):
    coords = torch.stack(torch.meshgrid(torch.arange(agents), torch.arange(ws), torch.arange(ws),
                                        indexing="ij")).flatten(1)  # 3, n
    rel = coords[:, :, None] - coords[:, None, :]  # 3, n, n
    span = 2 * ws - 1
    return (rel[0] + agents - 1) * span * span + (rel[1] + ws - 1) * span + (rel[2] + ws - 1)


class Attention(nn.Module):
    """Attention over all agents' cells of one group: x [G, L, ws, ws, C], mask [G, L, ws, ws]."""

    def __init__(self, dim, dim_head, agents, ws):
        super().__init__()
        self.heads = dim // dim_head
        self.scale = dim_head ** -0.5
        self.to_qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.to_out = nn.Sequential(nn.Linear(dim, dim, bias=False), nn.Dropout(0.0))
        self.relative_position_bias_table = nn.Embedding((2 * agents - 1) * (2 * ws - 1) ** 2, self.heads)
        self.register_buffer("relative_position_index", relative_position_index(agents, ws))

    def forward(self, x, mask):
        g, l, ws, _, c = x.shape
        tokens = x.reshape(g, l * ws * ws, c)
        q, k, v = self.to_qkv(tokens).chunk(3, dim=-1)
        split = lambda t: t.reshape(g, -1, self.heads, c // self.heads).transpose(1, 2)
        q, k, v = split(q) * self.scale, split(k), split(v)
        sim = q @ k.transpose(-1, -2)
        bias = self.relative_position_bias_table(self.relative_position_index)  # n, n, heads
        sim = sim + bias.permute(2, 0, 1).to(sim.dtype)
        key_mask = mask.reshape(g, 1, 1, l * ws * ws)
        sim = sim.masked_fill(key_mask == 0, float("-inf"))
        out = sim.softmax(dim=-1) @ v  # g, heads, n, dh
        out = out.transpose(1, 2).reshape(g, l, ws, ws, c)
        return self.to_out(out)


def to_windows(x, ws):
    """[L, H, W, C] -> [G, L, ws, ws, C], group (X, Y) = rows X*ws + w1, cols Y*ws + w2."""
    l, h, w, c = x.shape
    x = x.reshape(l, h // ws, ws, w // ws, ws, c).permute(1, 3, 0, 2, 4, 5)
    return x.reshape(-1, l, ws, ws, c)


def from_windows(x, l, h, w, ws):
    c = x.shape[-1]
    x = x.reshape(h // ws, w // ws, l, ws, ws, c).permute(2, 0, 3, 1, 4, 5)
    return x.reshape(l, h, w, c)


def to_grid(x, ws):
    """[L, H, W, C] -> [G, L, ws, ws, C], group (X, Y) = rows w1*(H/ws) + X, cols w2*(W/ws) + Y."""
    l, h, w, c = x.shape
    x = x.reshape(l, ws, h // ws, ws, w // ws, c).permute(2, 4, 0, 1, 3, 5)
    return x.reshape(-1, l, ws, ws, c)


def from_grid(x, l, h, w, ws):
    c = x.shape[-1]
    x = x.reshape(h // ws, w // ws, l, ws, ws, c).permute(2, 3, 0, 4, 1, 5)
    return x.reshape(l, h, w, c)


class SwapFusionBlockMask(nn.Module):
    def __init__(self, dim, mlp_dim, dim_head, ws, agents):
        super().__init__()
        self.ws = ws
        self.window_attention = PreNormResidual(dim, Attention(dim, dim_head, agents, ws))
        self.window_ffd = PreNormResidual(dim, FeedForward(dim, mlp_dim))
        self.grid_attention = PreNormResidual(dim, Attention(dim, dim_head, agents, ws))
        self.grid_ffd = PreNormResidual(dim, FeedForward(dim, mlp_dim))

    def forward(self, x, mask):
        """x [L, H, W, C], mask [L, H, W]."""
        l, h, w, _ = x.shape
        ws = self.ws
        m = to_windows(mask[..., None], ws)[..., 0]
        y = to_windows(x, ws)
        y = self.window_ffd(self.window_attention(y, mask=m))
        x = from_windows(y, l, h, w, ws)
        m = to_grid(mask[..., None], ws)[..., 0]
        y = to_grid(x, ws)
        y = self.grid_ffd(self.grid_attention(y, mask=m))
        return from_grid(y, l, h, w, ws)


class Mean(nn.Module):
    def forward(self, x):
        return x.mean(dim=0)


class Identity(nn.Module):
    def forward(self, x):
        return x


class SwapFusionEncoder(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        dim = cfg["input_dim"]
        self.layers = nn.ModuleList([
            SwapFusionBlockMask(dim, cfg["mlp_dim"], cfg["dim_head"], cfg["window_size"], cfg["agent_size"])
            for _ in range(cfg["depth"])])
        # 0: mean over slots, 1: layout change, 2: LayerNorm, 3: Linear (official indices)
        self.mlp_head = nn.Sequential(Mean(), Identity(), nn.LayerNorm(dim), nn.Linear(dim, dim))

    def forward(self, x, mask):
        """x [L, C, H, W], mask [L, H, W] -> F_c [C, H, W]."""
        x = x.permute(0, 2, 3, 1)
        for block in self.layers:
            x = block(x, mask)
        return self.mlp_head(x).permute(2, 0, 1)
