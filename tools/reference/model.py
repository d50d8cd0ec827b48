"""The whole CoBEVMoE inference path from a scene to segmentation, stage by stage."""
import torch
from torch import nn

from . import geometry
from .comoe import CoMoE, FusionModule, comoe_fusion
from .compressor import NaiveCompressor
from .decoder import BevSegHead, NaiveDecoder
from .encoder import FAXModule, ResnetEncoder, encode_scene
from .swap_fusion import SwapFusionEncoder


class CoBEVMoE(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        # The camera encoder when the config has `encoder` and `fax` (section 7); without them the
        # model starts from BEV features.
        if cfg.get("encoder") or cfg.get("fax"):
            if not (cfg.get("encoder") and cfg.get("fax")):
                raise ValueError("a config with encoder needs fax as well, and the reverse")
            self.encoder = ResnetEncoder(cfg["encoder"])
            self.fax = FAXModule(cfg["fax"], self.encoder.output_shapes)
        else:
            self.encoder = None
            self.fax = None
        fusion = cfg["fax_fusion"]
        # The NaiveCompressor when the config has compression > 0 (the official `compression`
        # argument): every agent's map, before the warp.
        ratio = cfg.get("compression") or 0
        self.naive_compressor = NaiveCompressor(fusion["input_dim"], ratio) if ratio > 0 else None
        self.fusion_net = SwapFusionEncoder(fusion)
        # CoBEVMoE when the config has `comoe` (it then needs `fusion_module` too, as the released
        # model builds both); without it, plain CoBEVT: the decoder reads F_c.
        if cfg.get("comoe"):
            if not cfg.get("fusion_module"):
                raise ValueError("a config with comoe needs fusion_module as well")
            self.comoe = CoMoE(cfg["comoe"], cfg["max_cav"])
            self.fusion_module = FusionModule(cfg["fusion_module"], cfg["max_cav"])
        else:
            self.comoe = None
            self.fusion_module = None
        dec = cfg["decoder"]
        self.decoder = NaiveDecoder(dec["input_dim"], dec["num_ch_dec"])
        self.seg_head = BevSegHead(cfg["target"], cfg["seg_head_dim"], cfg["output_class"],
                                   cfg.get("output_class_static"))

    def forward(self, features=None, poses=None, transforms=None, images=None, intrinsics=None,
                extrinsics=None, trace=None):
        """features [N, C, H, W] (agent 0 the ego), or camera input for every agent: images
        [N, M, Hi, Wi, 3] u8, intrinsics [N, M, 3, 3], extrinsics [N, M, 4, 4] (section 7; the
        encoder's stages go into `trace` when given, its output into out["bev"]); poses [N, 6]
        or transforms [N, 4, 4]."""
        cfg = self.cfg
        bev = None
        if images is not None:
            if features is not None:
                raise ValueError("give features or images, not both")
            if self.encoder is None:
                raise ValueError("this model has no camera encoder (no encoder/fax config): it runs from BEV features")
            features = bev = encode_scene(self.encoder, self.fax, images, intrinsics, extrinsics, trace)
        elif features is None:
            raise ValueError("give features or images")
        slots = cfg["max_cav"]
        _, c, h, w = features.shape
        dtype = features.dtype
        if transforms is None:
            transforms = geometry.agent_transforms(poses)
        transforms = transforms.to(torch.float64)
        kept, dropped = geometry.select_agents(transforms, cfg["com_range"], slots)
        x = torch.zeros(slots, c, h, w, dtype=dtype)
        x[:len(kept)] = features[kept]
        compressed = None
        if self.naive_compressor is not None:
            # As the official forward: each agent's map is compressed and restored before the
            # agents are padded into slots (padded slots stay zero) and warped.
            compressed, restored = self.naive_compressor(features[kept])
            x[:len(kept)] = restored
        t = torch.eye(4, dtype=torch.float64).repeat(slots, 1, 1)
        t[:len(kept)] = transforms[kept]
        cav_mask = torch.zeros(slots, dtype=dtype)
        cav_mask[:len(kept)] = 1
        sttf = cfg["sttf"]
        cell = sttf["resolution"] * sttf["downsample_rate"]
        # The features are warped in the transposed frame (C, W, H), so their affine's centre is
        # taken from that frame's sizes; the ROI mask uses the plain (H, W) frame (section 3).
        affines = torch.stack([geometry.sttf_affine(t[i], h, w, cell) for i in range(slots)])
        feature_affines = torch.stack([geometry.sttf_affine(t[i], w, h, cell) for i in range(slots)])
        warped = geometry.sttf_warp(x, feature_affines.to(dtype))
        if sttf.get("use_roi_mask", True):
            mask = geometry.roi_mask(affines.to(dtype), cav_mask, h, w, dtype)
        else:
            mask = cav_mask[:, None, None].expand(slots, h, w).clone()
        f_c = self.fusion_net(warped, mask)
        out = {"kept": kept, "dropped": dropped, "transforms": t, "affines": affines,
               "cav_mask": cav_mask, "warped": warped, "roi_mask": mask, "f_c": f_c}
        if bev is not None:
            out["bev"] = bev
        if compressed is not None:
            out["compressed"], out["restored"] = compressed, x[:len(kept)].clone()
        fused = f_c
        if self.comoe is not None:
            moe = comoe_fusion(self.comoe, self.fusion_module, warped, cav_mask, f_c)
            out.update(moe)
            fused = moe["fused"]
        out["fused"] = fused
        y = self.decoder(fused[None])
        for name, logits in self.seg_head(y).items():
            out[f"{name}_logits"] = logits[0]
            out[f"{name}_prob"] = logits[0].softmax(dim=0)
            out[f"{name}_map"] = logits[0].argmax(dim=0).to(torch.uint8)
        return out


def iou_per_class(pred, truth, classes):
    """CoBEVT's per-frame IoU: a class absent from both prediction and truth scores 0."""
    scores = []
    for k in classes:
        p, t = pred == k, truth == k
        union = (p | t).sum().item()
        scores.append((p & t).sum().item() / union if union else 0.0)
    return scores
