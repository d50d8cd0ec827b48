"""The camera encoder: four cameras' images to an agent's BEV map (CoBEVT's ResNet34 and FAX).

Written from docs/numerics.md section 7 and checked against the official code (CoBEVT
`resnet_ms.py`, `fax_modules.py`) by comparison, not copied from it. Attribute names give the
official state_dict keys: `encoder.encoder.*` (torchvision's ResNet layout) and `fax.*`.

Everything runs in the dtype of the parameters (float64 for the goldens); the camera geometry
(pixel grids, BEV grids, inverse intrinsics) is computed in that dtype too.

Shapes: N agents, M cameras each; images [N, M, H, W, 3] u8 RGB, intrinsics [N, M, 3, 3],
extrinsics [N, M, 4, 4] (camera to vehicle, although the official code names it E_inv).
"""
import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# torchvision's BasicBlock counts per stage; deeper ResNets use bottleneck blocks (not supported).
RESNET_BLOCKS = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}
RESNET_CHANNELS = (64, 128, 256, 512)


# ---------------------------------------------------------------------------------------------
# Images


def resize_images(x, height, width):
    """Bilinear resize of float images [..., 3, H, W] with half-pixel centres (source coordinate
    (i + 0.5) * H / height - 0.5, clamped at the border; no antialiasing), the engine's resize
    for images not at the model's size. The official loader resizes 8-bit BGR with OpenCV
    before normalising; fidelity is defined on images already at the model's size."""
    if tuple(x.shape[-2:]) == (height, width):
        return x
    lead = x.shape[:-3]
    y = F.interpolate(x.reshape(-1, *x.shape[-3:]), size=(height, width), mode="bilinear",
                      align_corners=False, antialias=False)
    return y.reshape(*lead, *y.shape[-3:])


def prepare_images(images, height, width, dtype=torch.float64):
    """u8 RGB [..., H, W, 3] -> the network's input [..., 3, height, width]: x / 255, resized
    when not at the model's size, then (x - mean) / std per channel (ImageNet)."""
    if images.dtype != torch.uint8:
        raise ValueError(f"images must be u8 RGB, got {images.dtype}")
    x = images.to(dtype).movedim(-1, -3) / 255.0
    x = resize_images(x, height, width)
    mean = torch.tensor(IMAGENET_MEAN, dtype=dtype)[:, None, None]
    std = torch.tensor(IMAGENET_STD, dtype=dtype)[:, None, None]
    return (x - mean) / std


# ---------------------------------------------------------------------------------------------
# ResNet (torchvision layout, keys encoder.encoder.*)


class BasicBlock(nn.Module):
    def __init__(self, c_in, c_out, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        # a 1x1 strided conv and BN wherever the shape changes (downsample.0, downsample.1)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x):
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        skip = x if self.downsample is None else self.downsample(x)
        return torch.relu(y + skip)


class ResNet(nn.Module):
    """The trunk without avgpool and fc (the official encoder never runs them; a checkpoint's
    `fc.*` tensors are not loaded)."""

    def __init__(self, num_layers):
        super().__init__()
        if num_layers not in RESNET_BLOCKS:
            raise ValueError(f"ResNet{num_layers} is not supported (only {sorted(RESNET_BLOCKS)})")
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        c_in = 64
        for s, (blocks, c) in enumerate(zip(RESNET_BLOCKS[num_layers], RESNET_CHANNELS)):
            stride = 1 if s == 0 else 2
            layer = [BasicBlock(c_in, c, stride)] + [BasicBlock(c, c, 1) for _ in range(blocks - 1)]
            setattr(self, f"layer{s + 1}", nn.Sequential(*layer))
            c_in = c

    def forward(self, x):
        """x [B, 3, H, W] normalised -> the outputs of layer1..layer4."""
        x = torch.relu(self.bn1(self.conv1(x)))
        x = F.max_pool2d(x, 3, 2, 1)
        out = []
        for s in range(4):
            x = getattr(self, f"layer{s + 1}")(x)
            out.append(x)
        return out


def conv_out(n, k, s, p):
    return (n + 2 * p - k) // s + 1


def resnet_level_shapes(encoder_cfg):
    """[(C, h, w)] of the picked ResNet levels for images of the encoder's size, by the convs'
    arithmetic (the official code runs a dummy image through the network for this)."""
    h, w = encoder_cfg["image_height"], encoder_cfg["image_width"]
    h, w = conv_out(h, 7, 2, 3), conv_out(w, 7, 2, 3)  # conv1
    h, w = conv_out(h, 3, 2, 1), conv_out(w, 3, 2, 1)  # max-pool
    shapes = []
    for s, c in enumerate(RESNET_CHANNELS):
        if s > 0:
            h, w = conv_out(h, 3, 2, 1), conv_out(w, 3, 2, 1)
        shapes.append((c, h, w))
    return [shapes[i] for i in encoder_cfg["id_pick"]]


class ResnetEncoder(nn.Module):
    """`encoder`: ResNet levels id_pick of normalised images [B, 3, H, W]."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.encoder = ResNet(cfg["num_layers"])
        self.output_shapes = resnet_level_shapes(cfg)

    def forward(self, x):
        levels = self.encoder(x)
        return [levels[i] for i in self.cfg["id_pick"]]


# ---------------------------------------------------------------------------------------------
# Grids and windows


def unit_grid(height, width, dtype=torch.float64):
    """[3, height, width]: row 0 linspace(0, 1, width) along the columns, row 1 linspace(0, 1,
    height) along the rows, row 2 ones. Both ends included: the official grids' convention."""
    xs = torch.linspace(0, 1, width, dtype=dtype)
    ys = torch.linspace(0, 1, height, dtype=dtype)
    return torch.stack([xs[None, :].expand(height, width), ys[:, None].expand(height, width),
                        torch.ones(height, width, dtype=dtype)])


def view_matrix(bev_height, bev_width, h_meters, w_meters, offset):
    """Vehicle metres (x forward, y left) to BEV pixels (column, row): forward is up, left is left."""
    sh, sw = bev_height / h_meters, bev_width / w_meters
    return torch.tensor([[0.0, -sw, bev_width / 2.0],
                         [-sh, 0.0, bev_height * offset + bev_height / 2.0],
                         [0.0, 0.0, 1.0]], dtype=torch.float64)


def bev_world_grid(bev, scale):
    """[2, H, W] vehicle-frame metres of the BEV cells at 1/scale: the unit grid stretched to
    the full BEV's pixel size (not the cell centres), then through the inverse view matrix."""
    h, w = bev["bev_height"] // scale, bev["bev_width"] // scale
    g = unit_grid(h, w)
    g[0] *= bev["bev_width"]
    g[1] *= bev["bev_height"]
    v_inv = torch.linalg.inv(view_matrix(bev["bev_height"], bev["bev_width"], bev["h_meters"],
                                         bev["w_meters"], bev["offset"]))
    return (v_inv @ g.reshape(3, -1)).reshape(3, h, w)[:2]


def image_plane(feat_height, feat_width, image_height, image_width):
    """[3, h*w] homogeneous pixel coordinates of a feature level: linspace(0, 1) scaled by the
    model's image size, so (0, 0) and (W, H) are the corners, not the cells' centres."""
    g = unit_grid(feat_height, feat_width)
    g[0] *= image_width
    g[1] *= image_height
    return g.reshape(3, -1)


def channels_last(x):
    return x.movedim(-3, -1)


def to_windows(x, wh, ww):
    """[..., H, W, d] -> [..., X, Y, wh, ww, d]: window (X, Y) holds rows X*wh + i, cols Y*ww + j."""
    *lead, h, w, d = x.shape
    n = len(lead)
    x = x.reshape(*lead, h // wh, wh, w // ww, ww, d)
    return x.permute(*range(n), n, n + 2, n + 1, n + 3, n + 4)


def to_grid(x, wh, ww):
    """[..., H, W, d] -> [..., X, Y, wh, ww, d]: group (X, Y) holds rows i*(H/wh) + X,
    cols j*(W/ww) + Y (dilated: one cell of every (H/wh) x (W/ww) block)."""
    *lead, h, w, d = x.shape
    n = len(lead)
    x = x.reshape(*lead, wh, h // wh, ww, w // ww, d)
    return x.permute(*range(n), n + 1, n + 3, n, n + 2, n + 4)


def from_windows(x):
    """[..., X, Y, wh, ww, d] -> [..., X*wh, Y*ww, d], the inverse of to_windows."""
    *lead, gx, gy, wh, ww, d = x.shape
    n = len(lead)
    return x.permute(*range(n), n, n + 2, n + 1, n + 3, n + 4).reshape(*lead, gx * wh, gy * ww, d)


def pad_to_multiple(x, wh, ww):
    """Zero padding of [..., h, w] at the bottom and right to multiples of the window."""
    h, w = x.shape[-2:]
    return F.pad(x, (0, -w % ww, 0, -h % wh), value=0.0)


def unit_channels(x):
    """x / (|x| + 1e-7) over the channel dim of [B, d, H, W]."""
    return x / (x.norm(dim=1, keepdim=True) + 1e-7)


# ---------------------------------------------------------------------------------------------
# FAX (keys fax.*)


class BEVEmbedding(nn.Module):
    def __init__(self, dim, bev):
        super().__init__()
        self.bev = bev
        s0 = bev["upsample_scales"][0]
        self.learned_features = nn.Parameter(bev["sigma"] * torch.randn(dim, bev["bev_height"] // s0,
                                                                        bev["bev_width"] // s0))
        # the official grid buffers are not in the state_dict; computed here in float64
        for i, scale in enumerate(bev["upsample_scales"]):
            self.register_buffer(f"grid{i}", bev_world_grid(bev, scale), persistent=False)


class CrossWinAttention(nn.Module):
    """Each query window attends to the key window of the same flat index (X*Y + y order on
    both sides), over every camera's keys of it jointly (one softmax); the projected result is
    averaged over the query's cameras and the skip is added."""

    def __init__(self, dim, heads, dim_head, qkv_bias):
        super().__init__()
        self.heads, self.dim_head = heads, dim_head
        self.scale = dim_head ** -0.5
        self.to_q = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, heads * dim_head, bias=qkv_bias))
        self.to_k = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, heads * dim_head, bias=qkv_bias))
        self.to_v = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, heads * dim_head, bias=qkv_bias))
        self.proj = nn.Linear(heads * dim_head, dim)

    def forward(self, q, k, v, skip=None):
        """q [b, nq, X, Y, W1, W2, d], k and v [b, n, x, y, w1, w2, d] -> [b, X, Y, W1, W2, d]."""
        b, nq, gx, gy, qh, qw, _ = q.shape
        if gx * gy != k.shape[2] * k.shape[3]:
            raise ValueError(f"{gx} x {gy} query windows for {k.shape[2]} x {k.shape[3]} key windows")
        # b, windows, (cameras, cells), d
        flat = lambda t: t.permute(0, 2, 3, 1, 4, 5, 6).reshape(b, gx * gy, -1, t.shape[-1])
        heads = lambda t: t.reshape(*t.shape[:3], self.heads, self.dim_head).transpose(2, 3)
        q, k, v = heads(self.to_q(flat(q))), heads(self.to_k(flat(k))), heads(self.to_v(flat(v)))
        att = (self.scale * (q @ k.transpose(-1, -2))).softmax(dim=-1)  # b, windows, heads, Q, K
        a = (att @ v).transpose(2, 3).reshape(b, gx * gy, nq * qh * qw, -1)  # heads merged head-major
        z = self.proj(a).reshape(b, gx, gy, nq, qh, qw, -1).mean(dim=3)
        return z if skip is None else z + skip


class CrossViewSwapAttention(nn.Module):
    def __init__(self, index, feat_shape, dim, cross_view, swap):
        super().__init__()
        feat_dim, feat_h, feat_w = feat_shape
        self.register_buffer("image_plane", image_plane(feat_h, feat_w, cross_view["image_height"],
                                                        cross_view["image_width"]), persistent=False)
        self.feature_linear = nn.Sequential(nn.BatchNorm2d(feat_dim), nn.ReLU(), nn.Conv2d(feat_dim, dim, 1, bias=False))
        self.feature_proj = None
        if not cross_view["no_image_features"]:
            self.feature_proj = nn.Sequential(nn.BatchNorm2d(feat_dim), nn.ReLU(), nn.Conv2d(feat_dim, dim, 1, bias=False))
        self.bev_embed_flag = bool(swap["bev_embedding_flag"][index])
        if self.bev_embed_flag:
            self.bev_embed = nn.Conv2d(2, dim, 1)
        self.img_embed = nn.Conv2d(4, dim, 1, bias=False)
        self.cam_embed = nn.Conv2d(4, dim, 1, bias=False)
        self.q_win_size = tuple(swap["q_win_size"][index])
        self.feat_win_size = tuple(swap["feat_win_size"][index])
        heads, dim_head = cross_view["heads"][index], cross_view["dim_head"][index]
        self.cross_win_attend_1 = CrossWinAttention(dim, heads, dim_head, cross_view["qkv_bias"])
        self.cross_win_attend_2 = CrossWinAttention(dim, heads, dim_head, cross_view["qkv_bias"])
        self.skip = cross_view["skip"]
        self.prenorm_1 = nn.LayerNorm(dim)
        self.prenorm_2 = nn.LayerNorm(dim)
        self.mlp_1 = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        self.mlp_2 = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        self.postnorm = nn.LayerNorm(dim)

    def forward(self, x, world, feature, i_inv, e_inv, trace=None, tag=""):
        """x [b, d, H, W] (the BEV so far), world [2, H, W] (this level's BEV grid), feature
        [b, n, C, h, w], i_inv [b, n, 3, 3], e_inv [b, n, 4, 4] -> [b, d, H, W]."""
        b, n, _, h, w = feature.shape
        dt = x.dtype
        keep = (lambda k, v: trace.__setitem__(tag + k, v)) if trace is not None else (lambda k, v: None)
        # Camera centre: the extrinsic's last column (position and 1), embedded like a point.
        c_embed = self.cam_embed(e_inv[..., 3:].reshape(b * n, 4, 1, 1))  # (b n), d, 1, 1
        # Each feature cell's ray: inverse intrinsics on the pixel grid, homogeneous 1, extrinsic.
        cam = i_inv @ self.image_plane.to(dt)  # b, n, 3, h*w
        cam = torch.cat([cam, torch.ones_like(cam[:, :, :1])], dim=2)
        d = (e_inv @ cam).reshape(b * n, 4, h, w)
        img_embed = unit_channels(self.img_embed(d) - c_embed)  # (b n), d, h, w
        keep("img_embed", img_embed)
        feat = feature.flatten(0, 1)
        key = img_embed if self.feature_proj is None else img_embed + self.feature_proj(feat)
        val = self.feature_linear(feat)
        key, val = key.reshape(b, n, *key.shape[1:]), val.reshape(b, n, *val.shape[1:])
        keep("key", key)
        keep("value", val)
        if self.bev_embed_flag:
            # per camera: the BEV cell's embedded position minus the camera centre's, unit length
            bev_embed = unit_channels(self.bev_embed(world[None].to(dt)) - c_embed)  # (b n), d, H, W
            keep("bev_embed", bev_embed)
            query = bev_embed.reshape(b, n, *bev_embed.shape[1:]) + x[:, None]
        else:
            query = x[:, None]  # one query for all cameras
        fh, fw = self.feat_win_size
        key, val = channels_last(pad_to_multiple(key, fh, fw)), channels_last(pad_to_multiple(val, fh, fw))
        qh, qw = self.q_win_size
        # local BEV windows against local image windows
        skip = to_windows(channels_last(x), qh, qw) if self.skip else None
        z = from_windows(self.cross_win_attend_1(to_windows(channels_last(query), qh, qw),
                                                 to_windows(key, fh, fw), to_windows(val, fh, fw), skip))
        keep("attend_1", z.movedim(-1, 1))
        z = z + self.mlp_1(self.prenorm_1(z))  # b, H, W, d
        keep("window", z.movedim(-1, 1))
        # local BEV windows against dilated image grids. The official code repeats the query for
        # the n cameras and averages n identical results; one copy gives the same values.
        skip = to_windows(z, qh, qw) if self.skip else None
        z = from_windows(self.cross_win_attend_2(to_windows(z, qh, qw)[:, None],
                                                 to_grid(key, fh, fw), to_grid(val, fh, fw), skip))
        keep("attend_2", z.movedim(-1, 1))
        z = z + self.mlp_2(self.prenorm_2(z))
        return self.postnorm(z).movedim(-1, 1)


class Bottleneck(nn.Module):
    """torchvision's Bottleneck(c, c // 4) at stride 1: 1x1 to c/4, 3x3, 1x1 back to c, identity skip."""

    def __init__(self, c):
        super().__init__()
        m = c // 4
        self.conv1 = nn.Conv2d(c, m, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(m)
        self.conv2 = nn.Conv2d(m, m, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(m)
        self.conv3 = nn.Conv2d(m, c, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(c)

    def forward(self, x):
        y = torch.relu(self.bn1(self.conv1(x)))
        y = torch.relu(self.bn2(self.conv2(y)))
        return torch.relu(self.bn3(self.conv3(y)) + x)


def downsample_block(c_in, c_out):
    """3x3 conv to c_in/4, PixelUnshuffle(2) (channel c*4 + 2*i + j from (2y + i, 2x + j)), 3x3
    conv, BN, ReLU, 1x1 conv, BN; no skip. Nested once more, as the official keys are
    downsample_layers.{i}.0.{k}."""
    return nn.Sequential(nn.Sequential(
        nn.Conv2d(c_in, c_in // 4, 3, 1, 1, bias=False), nn.PixelUnshuffle(2),
        nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(),
        nn.Conv2d(c_out, c_out, 1, bias=False), nn.BatchNorm2d(c_out)))


def self_attention_index(ws):
    """[ws*ws, ws*ws]: (dy + ws - 1) * (2 ws - 1) + (dx + ws - 1) for tokens p, q in row-major order,
    (dy, dx) = position(p) - position(q)."""
    pos = torch.stack(torch.meshgrid(torch.arange(ws), torch.arange(ws), indexing="ij")).flatten(1)
    rel = pos[:, :, None] - pos[:, None, :] + ws - 1
    return rel[0] * (2 * ws - 1) + rel[1]


class SelfAttention(nn.Module):
    """Full attention over the BEV tokens with a learned relative position bias; no residual
    and no norm (`self_attn`)."""

    def __init__(self, dim, dim_head, window_size):
        super().__init__()
        self.heads = dim // dim_head
        self.scale = dim_head ** -0.5
        self.to_qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.to_out = nn.Sequential(nn.Linear(dim, dim, bias=False), nn.Dropout(0.0))
        self.rel_pos_bias = nn.Embedding((2 * window_size - 1) ** 2, self.heads)
        self.register_buffer("rel_pos_indices", self_attention_index(window_size), persistent=False)

    def forward(self, x):
        """x [b, d, H, W] with H * W = window_size^2 -> [b, d, H, W]."""
        b, d, h, w = x.shape
        t = x.flatten(2).transpose(1, 2)  # b, (h w), d
        q, k, v = self.to_qkv(t).chunk(3, dim=-1)
        split = lambda u: u.reshape(b, h * w, self.heads, -1).transpose(1, 2)
        q, k, v = split(q) * self.scale, split(k), split(v)
        sim = q @ k.transpose(-1, -2) + self.rel_pos_bias(self.rel_pos_indices).permute(2, 0, 1)
        out = (sim.softmax(dim=-1) @ v).transpose(1, 2).reshape(b, h * w, d)
        return self.to_out(out).transpose(1, 2).reshape(b, d, h, w)


class FAXModule(nn.Module):
    def __init__(self, cfg, level_shapes):
        """cfg: the `fax` arguments (official names); level_shapes [(C, h, w)] of the ResNet levels."""
        super().__init__()
        self.cfg = cfg
        dim, middle = cfg["dim"], cfg["middle"]
        if len(middle) != len(level_shapes):
            raise ValueError(f"fax.middle has {len(middle)} levels, the encoder gives {len(level_shapes)}")
        cross_view = {"no_image_features": False, "skip": True, **cfg["cross_view"]}
        self.bev_embedding = BEVEmbedding(dim[0], cfg["bev_embedding"])
        self.cross_views = nn.ModuleList([CrossViewSwapAttention(i, s, dim[i], cross_view, cfg["cross_view_swap"])
                                          for i, s in enumerate(level_shapes)])
        self.layers = nn.ModuleList([nn.Sequential(*[Bottleneck(dim[i]) for _ in range(m)])
                                     for i, m in enumerate(middle)])
        self.downsample_layers = nn.ModuleList([downsample_block(dim[i], dim[i + 1]) for i in range(len(middle) - 1)])
        sa = cfg["self_attn"]
        self.self_attn = SelfAttention(dim[-1], sa["dim_head"], sa["window_size"])

    def forward(self, features, intrinsics, extrinsics, trace=None):
        """features: per level [b, n, C, h, w]; intrinsics [b, n, 3, 3]; extrinsics [b, n, 4, 4]
        -> [b, d, H, W]. The intrinsics are used as given and inverted here."""
        b = features[0].shape[0]
        dt = self.bev_embedding.learned_features.dtype
        i_inv = torch.linalg.inv(intrinsics.to(dt))
        e_inv = extrinsics.to(dt)
        x = self.bev_embedding.learned_features[None].expand(b, -1, -1, -1)
        for i, (cross_view, feature, layer) in enumerate(zip(self.cross_views, features, self.layers)):
            world = getattr(self.bev_embedding, f"grid{i}")
            x = cross_view(x, world, feature, i_inv, e_inv, trace, f"fax.{i}.")
            if trace is not None:
                trace[f"fax.{i}.cross_view"] = x
            x = layer(x)
            if trace is not None:
                trace[f"fax.{i}.bottlenecks"] = x
            if i < len(self.downsample_layers):
                x = self.downsample_layers[i](x)
                if trace is not None:
                    trace[f"fax.{i}.downsample"] = x
        x = self.self_attn(x)
        if trace is not None:
            trace["fax.self_attn"] = x
        return x


def encode_scene(encoder, fax, images, intrinsics, extrinsics, trace=None):
    """One scene's camera input for N agents -> their BEV maps [N, C, H, W], in the parameters'
    dtype. images [N, M, Hi, Wi, 3] u8 RGB (resized to the model's size when they differ),
    intrinsics [N, M, 3, 3], extrinsics [N, M, 4, 4] camera to vehicle. `trace`, a dict, gets
    every stage: `input` [N*M, 3, H, W], `resnet.layer{k}` [N*M, C, h, w], per FAX level i
    `fax.{i}.img_embed`, `.bev_embed` (where the level has one), `.key`, `.value`, `.attend_1`,
    `.window`, `.attend_2`, `.cross_view`, `.bottlenecks`, `.downsample` (all but the last),
    and `fax.self_attn` (the output)."""
    n, m = images.shape[:2]
    if tuple(intrinsics.shape) != (n, m, 3, 3) or tuple(extrinsics.shape) != (n, m, 4, 4):
        raise ValueError(f"images {tuple(images.shape)} need intrinsics [{n}, {m}, 3, 3] and extrinsics "
                         f"[{n}, {m}, 4, 4], got {tuple(intrinsics.shape)} and {tuple(extrinsics.shape)}")
    cfg = encoder.cfg
    dt = encoder.encoder.conv1.weight.dtype
    x = prepare_images(images, cfg["image_height"], cfg["image_width"], dt).flatten(0, 1)
    levels = encoder(x)
    if trace is not None:
        trace["input"] = x
        for k, f in zip(cfg["id_pick"], levels):
            trace[f"resnet.layer{k + 1}"] = f
    features = [f.reshape(n, m, *f.shape[1:]) for f in levels]
    return fax(features, intrinsics, extrinsics, trace)
