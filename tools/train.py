"""Train the released CoBEVMoE architecture (and a CoBEVT-only twin) on the synthetic world.

Staged as the CoBEVT authors train it: the camera encoder on single vehicles first (ResNet34 +
FAX + decoder + heads, each vehicle against its own ground truth), then the fusion on the frozen
encoder's cached maps of every agent (SwapFusion + CoMoE + FusionModule + decoder + heads),
optionally end to end after that. The official encoder starts from ImageNet weights, which
cannot be had here; stage 0 stands in for them: the ResNet34 learns each pixel's class and
distance from the world's rendered labels (`--labels` scenes). Without it the BEV attention
and the backbone wait on each other: 3000 encoder steps from scratch stayed at the prior (road
IoU 0.3, vehicle 0.1). Every stage resumes from its checkpoint in the run folder (`--run`,
git-ignored), saved every few minutes and on Ctrl-C / SIGTERM.

  python tools/train.py backbone --data P --run R [--steps N]    stage 0, per-pixel labels
  python tools/train.py encoder --data D --run R [--steps N]     stage 1, single vehicles
  python tools/train.py cache   --data D --run R                 the frozen encoder's maps
  python tools/train.py fusion  --data D --run R [--cobevt]      stage 2, on the cached maps
  python tools/train.py export  --run R --out M.safetensors [--cobevt]

D is a folder of world scenes in the training format (`python -m tools.world --kind train
--format npz`); `--val V` a folder of held-out scenes (eval seeds) for the IoU printed every
`--val-every` steps. `export` writes what the official trainer writes (a raw state_dict,
net_epoch_bestval.pth, and config.yaml in the official layout) into R/export-<model>/ and runs
tools/convert.py --f16 on it, as a user converts any checkpoint.

The loss is the released one (docs/numerics.md section 6): d_coe * CE(dynamic, [1, d_weight]) +
s_coe * CE(static, [1, road_weight, lane_weight]) (+ 0.5 * DEML when CoMoE runs), AdamW with a
linear warm-up and a cosine schedule. bf16 autocast only where the CPU has bf16 matrix units
(AMX or AVX512-BF16: 3-4x faster there, 9x slower elsewhere).
"""
import argparse
import glob
import json
import math
import os
import signal
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F
import yaml
from torch import nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import convert  # noqa: E402
from reference import geometry  # noqa: E402
from reference.comoe import comoe_fusion  # noqa: E402
from reference.config import TRAIN_CAMERA, TRAIN_CAMERA_COBEVT  # noqa: E402
from reference.encoder import ResnetEncoder, encode_scene, prepare_images  # noqa: E402
from reference.model import CoBEVMoE, iou_per_class  # noqa: E402
from world.render import PIXEL_CLASSES  # noqa: E402

STAGES = ("backbone", "encoder", "fusion")
CHECKPOINT_SECONDS = 300


# ---------------------------------------------------------------------------------------------
# Machine


def bf16_units():
    """True where the CPU multiplies bf16 in hardware (AMX tiles or AVX512-BF16)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = f.read()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


# ---------------------------------------------------------------------------------------------
# Data


class World:
    """A folder of training scenes (`<name>.npz`: images [N, 4, S, S, 3] u8, intrinsics, extrinsics,
    poses [N, 6], gt_dynamic and gt_static [N, 256, 256], every agent's own ground truth)."""

    def __init__(self, folder, limit=None):
        self.folder, self.limit = folder, limit
        self.files = self._list()
        if not self.files:
            raise SystemExit(f"{folder}: no .npz scenes (make them with python -m tools.world --format npz)")
        self._agents = None

    def _list(self):
        files = sorted(glob.glob(os.path.join(self.folder, "*.npz")))
        return files[:self.limit] if self.limit else files

    def refresh(self):
        """Take in scenes written since (training may start while the world is still being
        rendered); scenes already listed keep their indices."""
        new = [f for f in self._list() if f not in set(self.files)]
        if new:
            start = len(self.files)
            self.files += new
            if self._agents is not None:
                for i, f in enumerate(new, start):
                    with np.load(f) as z:
                        self._agents += [(i, a) for a in range(z["poses"].shape[0])]

    def __len__(self):
        return len(self.files)

    def scene(self, i):
        with np.load(self.files[i]) as z:
            return {k: z[k] for k in z.files}

    def agents(self):
        """[(scene, agent)] over the folder, read from the poses' lengths once."""
        if self._agents is None:
            pairs = []
            for i, f in enumerate(self.files):
                with np.load(f) as z:
                    n = z["poses"].shape[0]
                pairs += [(i, a) for a in range(n)]
            self._agents = pairs
        return self._agents


def camera_input(scene, agents):
    """Torch tensors of the given agents' cameras."""
    return (torch.from_numpy(scene["images"][agents]), torch.from_numpy(scene["intrinsics"][agents]),
            torch.from_numpy(scene["extrinsics"][agents]))


# ---------------------------------------------------------------------------------------------
# Model pieces


def config_for(cobevt):
    return TRAIN_CAMERA_COBEVT if cobevt else TRAIN_CAMERA


def single_vehicle(model, images, intrinsics, extrinsics):
    """Stage 1's forward: one vehicle's cameras -> its own map -> decoder -> heads (CoBEVT's
    SinBEVT: no fusion). Returns the heads' logits [classes, 256, 256]."""
    bev = encode_scene(model.encoder, model.fax, images[None], intrinsics[None], extrinsics[None])
    y = model.decoder(bev)
    return {k: v[0] for k, v in model.seg_head(y).items()}


def fused_forward(model, maps, poses):
    """Stage 2's forward: agents' maps [N, C, H, W] and poses -> the heads' logits and DEML
    (the reference forward, training mode)."""
    out = model(features=maps, poses=poses)
    return {"dynamic": out["dynamic_logits"], "static": out["static_logits"]}, out.get("deml")


def geometric_init(fax, gain=2.0, sigma=0.1, key_features=0.3, seed=0):
    """A starting point for FAX from which its cross-attention sees geometry at step 0 (the
    architecture and every shape stay the released ones; only the initial values change).
    Per level, the camera-centre, ray and BEV-cell embeddings share one random map W of 3-D
    offsets, so that after their unit normalisation a BEV cell's query and a pixel's key hold
    W (cell - camera) and W (ray): random projections whose dot product is about the cosine
    between the cell's and the ray's directions. The query and key projections start equal
    (times `gain`), so that the logits start with that cosine; the learned BEV prior starts at
    `sigma` instead of 1 and the key's image-feature term at `key_features` of its default, so
    that neither drowns the geometry. From the official initialisation the attention starts
    uniform, and 1000 steps here learned nothing from the images (tools/README.md)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        fax.bev_embedding.learned_features.mul_(sigma)
        for cv in fax.cross_views:
            d = cv.img_embed.weight.shape[0]
            w = torch.randn(d, 4, generator=g, dtype=cv.img_embed.weight.dtype)
            cv.img_embed.weight.copy_(w[:, :, None, None])
            cv.cam_embed.weight.copy_(w[:, :, None, None])
            if cv.bev_embed_flag:
                # W (x, y, 0) + w_3, minus the camera's W c + w_3: the offset to the ground cell
                cv.bev_embed.weight.copy_(w[:, :2, None, None])
                cv.bev_embed.bias.copy_(w[:, 3])
            if cv.feature_proj is not None:
                cv.feature_proj[-1].weight.mul_(key_features)
            for att in (cv.cross_win_attend_1, cv.cross_win_attend_2):
                q, k = att.to_q[1], att.to_k[1]
                q.weight.mul_(gain)
                k.weight.copy_(q.weight)
                if q.bias is not None:
                    k.bias.copy_(q.bias)
        # The closing self-attention has no residual: from uniform attention its output is the
        # mean over the map, the same in every cell. Start it local instead, head h looking
        # about 2^(h-1) cells around (a Gaussian in the relative position bias).
        sa = fax.self_attn
        ws = int(round(math.sqrt(sa.rel_pos_indices.shape[0])))
        dy, dx = torch.meshgrid(torch.arange(2 * ws - 1) - (ws - 1), torch.arange(2 * ws - 1) - (ws - 1),
                                indexing="ij")
        r2 = (dy ** 2 + dx ** 2).flatten().to(sa.rel_pos_bias.weight.dtype)
        widths = 2.0 ** (torch.arange(sa.heads, dtype=r2.dtype) - 1)
        sa.rel_pos_bias.weight.copy_(-r2[:, None] / (2 * widths[None] ** 2))


class PixelNet(nn.Module):
    """Stage 0: the camera encoder's ResNet34 (`encoder.*`, the keys the encoder stage takes)
    with a 1x1 convolution per picked level to the pixel classes and a log-distance, upsampled
    to the image and summed."""

    def __init__(self, cfg):
        super().__init__()
        self.encoder = ResnetEncoder(cfg["encoder"])
        self.heads = nn.ModuleList(nn.Conv2d(c, len(PIXEL_CLASSES) + 1, 1) for c, _, _ in self.encoder.output_shapes)

    def forward(self, x):
        size = x.shape[-2:]
        return sum(F.interpolate(h(f), size=size, mode="bilinear", align_corners=False)
                   for h, f in zip(self.heads, self.encoder(x)))


class PixelLoss:
    """Class-weighted cross entropy over the pixel classes (rare markings and vehicles count
    more) plus L1 on log-distance where a ray hits something."""
    WEIGHTS = (1.0, 1.0, 4.0, 1.0, 4.0, 1.0)

    def __init__(self):
        self.weights = torch.tensor(self.WEIGHTS)

    def __call__(self, out, labels, depth):
        ce = F.cross_entropy(out[:, :-1], labels.long(), weight=self.weights)
        hit = torch.isfinite(depth)
        l1 = (out[:, -1][hit] - torch.log(depth[hit].clamp(min=0.5))).abs().mean()
        return ce + 0.5 * l1, {"pixel_ce": float(ce.detach()), "log_depth_l1": float(l1.detach())}


class Loss:
    def __init__(self, args):
        self.d_coe, self.s_coe, self.deml_coe = args.d_coe, args.s_coe, args.deml_coe
        self.w_dynamic = torch.tensor([1.0, args.d_weight])
        self.w_static = torch.tensor([1.0, args.road_weight, args.lane_weight])

    def __call__(self, logits, gt_dynamic, gt_static, deml=None):
        d = F.cross_entropy(logits["dynamic"][None].float(), gt_dynamic[None].long(), weight=self.w_dynamic)
        s = F.cross_entropy(logits["static"][None].float(), gt_static[None].long(), weight=self.w_static)
        total = self.d_coe * d + self.s_coe * s
        parts = {"dynamic": float(d.detach()), "static": float(s.detach())}
        if deml is not None and self.deml_coe:
            total = total + self.deml_coe * deml.float()
            parts["deml"] = float(deml.detach())
        return total, parts


def ious(logits, gt_dynamic, gt_static):
    """Per frame: [vehicle, road, lane] as CoBEVT scores them."""
    dyn = logits["dynamic"].argmax(0)
    sta = logits["static"].argmax(0)
    return iou_per_class(dyn, gt_dynamic, [1]) + iou_per_class(sta, gt_static, [1, 2])


def scene_correlation(scores, truths):
    """How much of what a model predicts differently from scene to scene is what differs in the
    truth: the correlation over scenes and cells of (score - its mean over the scenes) with
    (truth - its mean). 0 for a model that draws its prior whatever the cameras see; it rises
    long before the IoU does (run3: 0.11 after 500 steps while the IoU sat at the prior)."""
    s, t = np.stack(scores), np.stack(truths).astype(np.float64)
    s, t = s - s.mean(0), t - t.mean(0)
    den = math.sqrt(float((s * s).sum()) * float((t * t).sum()))
    return float((s * t).sum() / den) if den > 0 else 0.0


VAL_NAMES = ("vehicle", "road", "lane", "road corr", "vehicle corr")


def mean_iou(model, scenes, frame):
    """[vehicle, road, lane] IoU per frame, then the mean over the held-out scenes, and the
    scene correlations of the road and vehicle log-probabilities (`scene_correlation`);
    frame(model, i) -> (logits, gt_dynamic, gt_static) of scene i."""
    model.eval()
    scores, road, road_gt, veh, veh_gt = [], [], [], [], []
    with torch.no_grad():
        for i in range(scenes):
            logits, gd, gs = frame(model, i)
            scores.append(ious(logits, gd, gs))
            road.append(logits["static"].float().log_softmax(0)[1].numpy())
            road_gt.append((gs == 1).numpy())
            veh.append(logits["dynamic"].float().log_softmax(0)[1].numpy())
            veh_gt.append((gd == 1).numpy())
    return [float(v) for v in np.mean(scores, axis=0)] + [scene_correlation(road, road_gt),
                                                          scene_correlation(veh, veh_gt)]


# ---------------------------------------------------------------------------------------------
# Checkpoints and progress


class Checkpoint:
    """The stage's state in <run>/<model>/<stage>.pt, written atomically; resumed when present."""

    def __init__(self, run, model_name, stage):
        self.dir = os.path.join(run, model_name)
        os.makedirs(self.dir, exist_ok=True)
        self.path = os.path.join(self.dir, f"{stage}.pt")
        self.log = os.path.join(self.dir, f"{stage}.log.jsonl")

    def exists(self):
        return os.path.exists(self.path)

    def load(self):
        return torch.load(self.path, map_location="cpu", weights_only=False)

    def save(self, state):
        tmp = self.path + ".tmp"
        torch.save(state, tmp)
        os.replace(tmp, self.path)

    def append_log(self, record):
        with open(self.log, "a") as f:
            f.write(json.dumps(record, sort_keys=True) + "\n")


class Progress:
    """One line on stderr: step, loss (running mean), seconds per step, time left."""

    def __init__(self, total, start):
        self.total, self.start_step, self.t0 = total, start, time.time()
        self.mean = None

    def update(self, step, loss, extra=""):
        self.mean = loss if self.mean is None else 0.98 * self.mean + 0.02 * loss
        done = step - self.start_step
        per = (time.time() - self.t0) / max(done, 1)
        left = per * (self.total - step)
        width = 30
        fill = int(width * step / max(self.total, 1))
        bar = "#" * fill + "." * (width - fill)
        sys.stderr.write(f"\r[{bar}] {step}/{self.total} loss {self.mean:.4f} {per:.2f} s/step "
                         f"{left / 3600:.1f} h left {extra}  ")
        sys.stderr.flush()


class Stop:
    """Ctrl-C and SIGTERM ask the loop to save and leave at the end of the step."""

    def __init__(self):
        self.asked = False
        signal.signal(signal.SIGINT, self._ask)
        signal.signal(signal.SIGTERM, self._ask)

    def _ask(self, *_):
        self.asked = True


def schedule(step, total, warmup):
    if step < warmup:
        return (step + 1) / warmup
    t = (step - warmup) / max(total - warmup, 1)
    return 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))


def params_of(model, stage, frozen_backbone=False):
    if stage == "backbone":
        return list(model.parameters())
    if stage == "encoder":
        mods = [model.fax, model.decoder, model.seg_head]
        if not frozen_backbone:
            mods.append(model.encoder)
    else:
        mods = [model.fusion_net, model.decoder, model.seg_head]
        if model.comoe is not None:
            mods += [model.comoe, model.fusion_module]
    return [p for m in mods for p in m.parameters()]


# ---------------------------------------------------------------------------------------------
# Stages


def build_model(args, stage):
    """The model, its optimiser and the step to start from: the stage's checkpoint when there is
    one; else, for the fusion stage, the encoder stage's weights (encoder, FAX, decoder, heads)."""
    cfg = config_for(args.cobevt)
    torch.manual_seed(args.seed)
    model = PixelNet(TRAIN_CAMERA).float() if stage == "backbone" else CoBEVMoE(cfg).float()
    # one backbone and one encoder stage serve both models; each model has its own fusion stage
    ckpt = Checkpoint(args.run, stage if stage in ("backbone", "encoder") else model_name(args.cobevt), stage)
    origin = {}  # what the stage started from, kept in its checkpoints
    if stage == "encoder" and not ckpt.exists():
        pre = Checkpoint(args.run, "backbone", "backbone")
        if pre.exists():
            state = pre.load()
            keep = {k: v for k, v in state["model"].items() if k.startswith("encoder.")}
            model.load_state_dict(keep, strict=False)
            origin = {"backbone_steps": state["step"]}
            print(f"encoder stage starts from the backbone stage at step {state['step']} ({len(keep)} tensors)")
        else:
            print(f"no {pre.path}: the ResNet34 starts from scratch")
        if getattr(args, "geometric_init", False):
            geometric_init(model.fax, seed=args.seed)
            origin["geometric_init"] = True
            print("FAX starts from the geometric initialisation")
    if stage == "fusion" and not ckpt.exists():
        enc = Checkpoint(args.run, "encoder", "encoder")
        if not enc.exists():
            raise SystemExit(f"{enc.path}: train the encoder stage first")
        state = enc.load()["model"]
        keep = {k: v for k, v in state.items()
                if k.startswith(("encoder.", "fax.", "decoder.", "seg_head."))}
        missing = model.load_state_dict(keep, strict=False)
        print(f"fusion stage starts from the encoder stage at step {enc.load()['step']} "
              f"({len(keep)} tensors; {len(missing.missing_keys)} fusion tensors fresh)")
    params = params_of(model, stage, getattr(args, "freeze_backbone", False))
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)
    step = 0
    if ckpt.exists():
        state = ckpt.load()
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        step = state["step"]
        origin = state.get("origin", {})
        print(f"resumed {ckpt.path} at step {step}")
    return model, opt, step, ckpt, origin


def model_name(cobevt):
    return "cobevt" if cobevt else "cobevmoe"


def frozen_parts(args, stage, model):
    """The modules a stage does not train, kept in eval mode (BatchNorm's running statistics
    stay those they were trained with): the encoder and FAX in the fusion stage; the ResNet34 in
    the encoder stage with --freeze-backbone (stage 0 trained it)."""
    if stage == "fusion":
        return [model.encoder, model.fax]
    if stage == "encoder" and getattr(args, "freeze_backbone", False):
        return [model.encoder]
    return []


def train_mode(model, frozen):
    model.train()
    for m in frozen:
        m.eval()
        for p in m.parameters():
            p.requires_grad_(False)


def train_loop(args, stage, sample, loss_of, validate, val_names=VAL_NAMES):
    """The shared loop: sample(step) -> inputs, loss_of(model, inputs) -> (loss, parts);
    validate(model) -> scores named val_names, every --val-every steps (None: never)."""
    model, opt, step, ckpt, origin = build_model(args, stage)
    use_bf16 = bf16_units() and not args.no_bf16
    print(f"{stage} stage: {args.steps} steps, lr {args.lr}, bf16 autocast {'on' if use_bf16 else 'off'} "
          f"({'the CPU has bf16 units' if bf16_units() else 'no bf16 units on this CPU'}), "
          f"{torch.get_num_threads()} threads")
    stop = Stop()
    progress = Progress(args.steps, step)
    last_save = time.time()
    frozen = frozen_parts(args, stage, model)
    train_mode(model, frozen)

    def save():
        ckpt.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step,
                   "config": config_for(args.cobevt) if stage == "fusion" else TRAIN_CAMERA,
                   "args": vars(args), "stage": stage, "origin": origin})

    while step < args.steps and not stop.asked:
        for g in opt.param_groups:
            g["lr"] = args.lr * schedule(step, args.steps, args.warmup)
        inputs = sample(step)
        t0 = time.time()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=use_bf16):
            loss, parts = loss_of(model, inputs)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip)
        opt.step()
        step += 1
        progress.update(step, float(loss.detach()))
        if step % 50 == 0:
            ckpt.append_log({"step": step, "loss": float(loss), **parts, "seconds": time.time() - t0,
                             "lr": opt.param_groups[0]["lr"]})
        if validate is not None and step % args.val_every == 0:
            scores = validate(model)
            train_mode(model, frozen)
            ckpt.append_log({"step": step, "val": scores})
            named = ", ".join(f"{n} {v:.3f}" for n, v in zip(val_names, scores))
            sys.stderr.write(f"\nval at {step}: {named}\n")
        if time.time() - last_save > CHECKPOINT_SECONDS:
            save()
            last_save = time.time()
    save()
    sys.stderr.write(f"\nsaved {ckpt.path} at step {step}\n")


def run_encoder(args):
    world = World(args.data)
    val = World(args.val, args.val_scenes) if args.val else None

    def sample(step):
        if step % 200 == 0:
            world.refresh()
        pairs = world.agents()
        rng = np.random.default_rng([args.seed, step])
        i, a = pairs[rng.integers(len(pairs))]
        return world.scene(i), a

    loss_fn = Loss(args)

    def loss_of(model, inputs):
        scene, a = inputs
        images, k, e = camera_input(scene, [a])
        logits = single_vehicle(model, images[0], k[0], e[0])
        return loss_fn(logits, torch.from_numpy(scene["gt_dynamic"][a]), torch.from_numpy(scene["gt_static"][a]))

    def frame(model, i):
        scene = val.scene(i)
        images, k, e = camera_input(scene, [0])
        logits = single_vehicle(model, images[0], k[0], e[0])
        return logits, torch.from_numpy(scene["gt_dynamic"][0]), torch.from_numpy(scene["gt_static"][0])

    def validate(model):
        return mean_iou(model, len(val), frame)

    train_loop(args, "encoder", sample, loss_of, validate if val else None)


def pixel_held_out(scenes):
    """How many of the folder's last scenes are scored but never trained on."""
    return max(1, min(8, scenes // 10))


def run_backbone(args):
    """Stage 0: two random agents' four cameras a step (8 images, for BatchNorm), against the
    rendered per-pixel classes and distances; the held-out scenes' pixel IoU per class."""
    world = World(args.data)
    if len(world) < 2:
        raise SystemExit(f"{args.data}: the backbone stage needs at least 2 scenes (one is held out)")
    held_out = pixel_held_out(len(world))
    with np.load(world.files[0]) as z:
        if "pixel_labels" not in z.files:
            raise SystemExit(f"{world.files[0]}: no pixel_labels (write the scenes with python -m tools.world --labels)")
    train = [p for p in world.agents() if p[0] < len(world) - held_out]
    size = (TRAIN_CAMERA["encoder"]["image_height"], TRAIN_CAMERA["encoder"]["image_width"])
    loss_fn = PixelLoss()

    def pixels(i, agents):
        scene = world.scene(i)
        x = prepare_images(torch.from_numpy(scene["images"][agents]), *size, torch.float32).flatten(0, 1)
        return (x, torch.from_numpy(scene["pixel_labels"][agents]).flatten(0, 1),
                torch.from_numpy(scene["pixel_depth"][agents].astype(np.float32)).flatten(0, 1))

    def sample(step):
        rng = np.random.default_rng([args.seed, step])
        parts = [pixels(*(lambda p: (p[0], [p[1]]))(train[rng.integers(len(train))])) for _ in range(2)]
        return [torch.cat(t) for t in zip(*parts)]

    def loss_of(model, inputs):
        x, labels, depth = inputs
        return loss_fn(model(x), labels, depth)

    def validate(model):
        model.eval()
        inter, union = np.zeros(len(PIXEL_CLASSES)), np.zeros(len(PIXEL_CLASSES))
        with torch.no_grad():
            for i in range(len(world) - held_out, len(world)):
                x, labels, _ = pixels(i, slice(None))
                pred = model(x)[:, :-1].argmax(1)
                for c in range(len(PIXEL_CLASSES)):
                    inter[c] += int(((pred == c) & (labels == c)).sum())
                    union[c] += int(((pred == c) | (labels == c)).sum())
        return [float(v) for v in inter / np.maximum(union, 1)]

    train_loop(args, "backbone", sample, loss_of, validate, PIXEL_CLASSES)


def cache_path(args, data):
    return os.path.join(args.run, "cache", os.path.basename(os.path.normpath(data)))


def run_cache(args):
    """Every agent's map from the frozen encoder (eval mode), f16, one file per scene."""
    ckpt = Checkpoint(args.run, "encoder", "encoder")
    if not ckpt.exists():
        raise SystemExit(f"{ckpt.path}: train the encoder stage first")
    state = ckpt.load()
    model = CoBEVMoE(TRAIN_CAMERA).float()
    model.load_state_dict(state["model"])
    model.eval()
    for data, limit in [(args.data, args.scenes)] + ([(args.val, args.val_scenes)] if args.val else []):
        world = World(data, limit)
        out = cache_path(args, data)
        os.makedirs(out, exist_ok=True)
        marker = os.path.join(out, "encoder_step")
        if os.path.exists(marker) and open(marker).read().strip() != str(state["step"]):
            raise SystemExit(f"{out} holds maps of another encoder step; remove it first")
        with open(marker, "w") as f:
            f.write(str(state["step"]))
        t0 = time.time()
        for i, f in enumerate(world.files):
            target = os.path.join(out, os.path.basename(f).replace(".npz", ".maps.npy"))
            if os.path.exists(target):
                continue
            scene = world.scene(i)
            with torch.no_grad():
                maps = encode_scene(model.encoder, model.fax, *camera_input(scene, slice(None)))
            np.save(target + ".tmp.npy", maps.half().numpy())
            os.replace(target + ".tmp.npy", target)
            sys.stderr.write(f"\r{data}: {i + 1}/{len(world)} scenes, {(time.time() - t0) / (i + 1):.2f} s each  ")
        sys.stderr.write("\n")


def fusion_inputs(scene, maps, ego, agents):
    """The scene seen from agent `ego` with the agents listed (ego first): maps, poses, the
    ego's ground truth."""
    order = [ego] + [a for a in agents if a != ego]
    return (torch.from_numpy(maps[order].astype(np.float32)), torch.from_numpy(scene["poses"][order]),
            torch.from_numpy(scene["gt_dynamic"][ego]), torch.from_numpy(scene["gt_static"][ego]))


def run_fusion(args):
    world = World(args.data, args.scenes)
    cache = cache_path(args, args.data)
    val = World(args.val, args.val_scenes) if args.val else None
    val_cache = cache_path(args, args.val) if args.val else None

    def maps_of(folder, f):
        p = os.path.join(folder, os.path.basename(f).replace(".npz", ".maps.npy"))
        if not os.path.exists(p):
            raise SystemExit(f"{p}: run `train.py cache` first")
        return np.load(p)

    def sample(step):
        # Any agent may be the ego, with a random subset of the others (the ego alone too), so
        # the fusion learns every agent count it will be given.
        rng = np.random.default_rng([args.seed, step])
        i = int(rng.integers(len(world)))
        scene = world.scene(i)
        n = scene["poses"].shape[0]
        ego = int(rng.integers(n))
        others = [a for a in range(n) if a != ego]
        k = int(rng.integers(0, len(others) + 1))
        chosen = sorted(rng.choice(others, size=k, replace=False).tolist()) if k else []
        return fusion_inputs(scene, maps_of(cache, world.files[i]), ego, chosen)

    loss_fn = Loss(args)

    def loss_of(model, inputs):
        maps, poses, gd, gs = inputs
        logits, deml = fused_forward(model, maps, poses)
        return loss_fn(logits, gd, gs, deml)

    def frame(model, i):
        scene = val.scene(i)
        maps, poses, gd, gs = fusion_inputs(scene, maps_of(val_cache, val.files[i]), 0,
                                            list(range(scene["poses"].shape[0])))
        return fused_forward(model, maps, poses)[0], gd, gs

    def validate(model):
        return mean_iou(model, len(val), frame)

    train_loop(args, "fusion", sample, loss_of, validate if val else None)


def run_export(args):
    """The official trainer's files (state_dict + config.yaml), then tools/convert.py --f16."""
    name = model_name(args.cobevt)
    ckpt = Checkpoint(args.run, name, "fusion")
    if not ckpt.exists():
        raise SystemExit(f"{ckpt.path}: no fusion-stage checkpoint")
    state = ckpt.load()
    cfg = config_for(args.cobevt)
    folder = os.path.join(args.run, f"export-{name}")
    os.makedirs(folder, exist_ok=True)
    pth, hyp = os.path.join(folder, "net_epoch_bestval.pth"), os.path.join(folder, "config.yaml")
    weights = state["model"]
    if args.features_only:
        # BEV maps in, no camera encoder: the fusion stage never changes the encoder, so the
        # CoBEVT twin runs on the maps of the CoBEVMoE file's encoder (tools/table1.py)
        weights = {k: v for k, v in weights.items() if not k.startswith(convert.CAMERA_PREFIXES)}
    torch.save(weights, pth)
    with open(hyp, "w") as f:
        yaml.safe_dump(convert.official_hypes(cfg), f, sort_keys=False)
    enc = Checkpoint(args.run, "encoder", "encoder").load()
    training = {"data": "the synthetic world of tools/world (training seeds), "
                        f"{cfg['encoder']['image_height']} x {cfg['encoder']['image_width']} images",
                "backbone_steps": enc.get("origin", {}).get("backbone_steps", 0),
                "encoder_steps": enc["step"], "fusion_steps": state["step"],
                "recipe": "tools/README.md, Training", "model": name + (" (BEV maps in)" if args.features_only else "")}
    extra = ["--training", json.dumps(training, sort_keys=True)]
    code = convert.main([pth, hyp, args.out, "--f16"] + extra)
    if code:
        raise SystemExit(code)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=("backbone", "encoder", "cache", "fusion", "export"))
    p.add_argument("--data", help="folder of training scenes (.npz)")
    p.add_argument("--val", help="folder of held-out scenes (.npz) for the IoU during training")
    p.add_argument("--val-scenes", type=int, default=16)
    p.add_argument("--scenes", type=int, help="cache and fusion: only the first N training scenes (all by default)")
    p.add_argument("--val-every", type=int, default=500)
    p.add_argument("--run", required=True, help="run folder (checkpoints, logs, caches)")
    p.add_argument("--out", help="export: the safetensors file to write")
    p.add_argument("--cobevt", action="store_true", help="the CoBEVT-only model (no CoMoE, no FusionModule)")
    p.add_argument("--features-only", action="store_true",
                   help="export: leave the camera encoder out (a model that takes BEV-feature scenes)")
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--lr", type=float, default=2e-4)
    p.add_argument("--weight-decay", type=float, default=1e-2)
    p.add_argument("--clip", type=float, default=5.0)
    p.add_argument("--d-coe", type=float, default=2.0)
    p.add_argument("--s-coe", type=float, default=1.0)
    p.add_argument("--deml-coe", type=float, default=0.5)
    p.add_argument("--d-weight", type=float, default=8.0, help="vehicle class weight")
    p.add_argument("--road-weight", type=float, default=1.0)
    p.add_argument("--lane-weight", type=float, default=4.0)
    p.add_argument("--freeze-backbone", action="store_true",
                   help="encoder stage: keep the ResNet34 of stage 0 fixed (no backward through it)")
    p.add_argument("--geometric-init", action="store_true",
                   help="encoder stage: start FAX's attention aligned with the cameras' geometry")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-bf16", action="store_true", help="never autocast to bf16")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.stage in ("backbone", "encoder", "cache", "fusion") and not args.data:
        p.error(f"{args.stage} needs --data")
    if args.stage == "export" and not args.out:
        p.error("export needs --out")
    {"backbone": run_backbone, "encoder": run_encoder, "cache": run_cache, "fusion": run_fusion, "export": run_export}[args.stage](args)


if __name__ == "__main__":
    main()
