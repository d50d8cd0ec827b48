"""The model configs we export: the tiny test models, the full OPV2V one and the fuzz micro model.

Key names are the official model arguments' (`model.args` of the config.yaml); `bev_shape` and
`com_range` are ours (docs/numerics.md section 9). `comoe` and `fusion_module` are the released
CoBEVMoE's (section 6); a config without them is plain CoBEVT.
"""


def comoe(feature_dim, mlp_input_dim, mlp_hidden_dim, latent_dim, pool_type, pool_kernel_size,
          pool_stride, padding_mode, use_residual, residual_weight, mask_fill_value=-1e9, kernel_size=3):
    return {"feature_dim": feature_dim, "mlp_input_dim": mlp_input_dim, "mlp_hidden_dim": mlp_hidden_dim,
            "latent_dim": latent_dim, "kernel_size": kernel_size, "pool_type": pool_type,
            "pool_kernel_size": pool_kernel_size, "pool_stride": pool_stride, "padding_mode": padding_mode,
            "mask_fill_value": float(mask_fill_value), "use_residual": use_residual,
            "residual_weight": float(residual_weight)}


def fusion_module(in_channels, out_channels, attention_reduction):
    return {"in_channels": in_channels, "out_channels": out_channels, "attention_reduction": attention_reduction}


TINY = {
    "max_cav": 3,
    "bev_shape": [16, 16],
    "com_range": 70.0,
    "fax_fusion": {"input_dim": 32, "mlp_dim": 64, "agent_size": 3, "window_size": 4,
                   "dim_head": 16, "depth": 1, "mask": True, "drop_out": 0.0},
    "sttf": {"resolution": 0.390625, "downsample_rate": 8, "use_roi_mask": True},
    "decoder": {"input_dim": 32, "num_layer": 3, "num_ch_dec": [8, 16, 32]},
    "seg_head_dim": 8,
    "target": "both",
    "output_class": 2,
    "output_class_static": 3,
    # dynamic pool 8/8: [32, 16, 16] -> [4, 2, 2] = 16 values per slot
    "comoe": comoe(32, 16, 64, 32, "dynamic", 8, 8, "reflect", True, 0.75),
    "fusion_module": fusion_module(32, 32, 4),
}

# The tiny model's other branches: static pooling ([32, 16, 16] -> [32, 2, 2] = 128), zero
# padding, no residual, a mask fill small enough that padded slots keep a non-zero gate weight,
# and an SE width (4 * 32 / 3 = 42) that is not a multiple of 4.
TINY_STATIC = {
    **TINY,
    "comoe": comoe(32, 128, 64, 32, "static", 2, 2, "constant", False, 1.0, mask_fill_value=-2.0),
    "fusion_module": fusion_module(32, 32, 3),
}

# The tiny model with the NaiveCompressor (`compression`, docs/numerics.md section 11) at ratio
# 4 (32 -> 8 channels sent), and a narrow CoMoE latent (8) so that its golden files stay small.
TINY_COMPRESS = {
    **TINY,
    "compression": 4,
    "comoe": comoe(32, 16, 64, 8, "dynamic", 8, 8, "reflect", True, 0.75),
}

# The published values (cobevmoe.yaml of the released code).
FULL = {
    "max_cav": 5,
    "bev_shape": [32, 32],
    "com_range": 70.0,
    "fax_fusion": {"input_dim": 128, "mlp_dim": 256, "agent_size": 5, "window_size": 8,
                   "dim_head": 32, "depth": 3, "mask": True, "drop_out": 0.1},
    "sttf": {"resolution": 0.390625, "downsample_rate": 8, "use_roi_mask": True},
    "decoder": {"input_dim": 128, "num_layer": 3, "num_ch_dec": [32, 64, 128]},
    "seg_head_dim": 32,
    "target": "both",
    "output_class": 2,
    "output_class_static": 3,
    # dynamic pool 8/8: [128, 32, 32] -> [16, 4, 4] = 256 values per slot
    "comoe": comoe(128, 256, 512, 128, "dynamic", 8, 8, "reflect", True, 1.0),
    "fusion_module": fusion_module(128, 128, 4),
}

# A micro model for the fuzz targets' seeds: every stage present, a few kilobytes.
MICRO = {
    "max_cav": 2,
    "bev_shape": [8, 8],
    "com_range": 70.0,
    "fax_fusion": {"input_dim": 8, "mlp_dim": 8, "agent_size": 2, "window_size": 4,
                   "dim_head": 4, "depth": 1, "mask": True, "drop_out": 0.0},
    "sttf": {"resolution": 0.390625, "downsample_rate": 8, "use_roi_mask": True},
    "decoder": {"input_dim": 8, "num_layer": 1, "num_ch_dec": [4]},
    "seg_head_dim": 4,
    "target": "both",
    "output_class": 2,
    "output_class_static": 3,
    # dynamic pool 4/4: [8, 8, 8] -> [2, 2, 2] = 8 values per slot
    "comoe": comoe(8, 8, 8, 4, "dynamic", 4, 4, "replicate", True, 1.0),
    "fusion_module": fusion_module(8, 8, 2),
}


# The camera encoder (docs/numerics.md section 7), official names (`model.args.encoder`, `.fax`).
def encoder(image_height, image_width, num_layers=34, id_pick=(1, 2, 3)):
    return {"num_layers": num_layers, "image_height": image_height, "image_width": image_width,
            "id_pick": list(id_pick)}


def fax(dim, heads, dim_head, q_win_size, feat_win_size, image_height, image_width, bev_height,
        bev_width, self_attn_dim_head, window_size, middle=(2, 2, 2), bev_embedding_flag=(True, False, False),
        h_meters=100.0, w_meters=100.0, upsample_scales=(2, 4, 8)):
    levels = len(middle)
    return {"dim": [dim] * levels, "middle": list(middle),
            "bev_embedding": {"sigma": 1.0, "bev_height": bev_height, "bev_width": bev_width,
                              "h_meters": float(h_meters), "w_meters": float(w_meters), "offset": 0.0,
                              "upsample_scales": list(upsample_scales)},
            "cross_view": {"image_height": image_height, "image_width": image_width,
                           "no_image_features": False, "skip": True, "heads": [heads] * levels,
                           "dim_head": [dim_head] * levels, "qkv_bias": True},
            "cross_view_swap": {"rel_pos_emb": False, "q_win_size": [list(w) for w in q_win_size],
                                "feat_win_size": [list(w) for w in feat_win_size],
                                "bev_embedding_flag": list(bev_embedding_flag)},
            "self_attn": {"dim_head": self_attn_dim_head, "dropout": 0.0, "window_size": window_size}}


# The published values (corpbevt.yaml and cobevmoe.yaml alike; self_attn dropout 0.1 there,
# inert at inference): 512 x 512 images, ResNet34 levels 64, 32, 16; BEV 128, 64, 32.
ENCODER_OPV2V = encoder(512, 512)
FAX_OPV2V = fax(128, 4, 32, [[16, 16], [16, 16], [32, 32]], [[8, 8], [8, 8], [16, 16]], 512, 512, 256, 256, 32, 32)
FAX_OPV2V["self_attn"]["dropout"] = 0.1

# The tiny model from 64 x 64 images (ResNet34 levels 8, 4, 2): BEV 64, 32, 16 in 4x4, 2x2, 2x2
# windows against image windows of 2, 2 and 1 (4x4, 2x2, 2x2 of them); [32, 16, 16] maps.
TINY_CAMERA = {
    **TINY,
    "encoder": encoder(64, 64),
    "fax": fax(32, 2, 16, [[16, 16], [16, 16], [8, 8]], [[2, 2], [2, 2], [1, 1]], 64, 64, 128, 128, 16, 16),
}

# What tools/train.py trains on the synthetic world (tools/world): the shipped default model's
# architecture, the published one with 128 x 128 images (ResNet34 levels 16, 8, 4; the same BEV
# query windows against image windows of 2, 2 and 4, so that both give 8 x 8, 4 x 4 and 1 x 1
# windows). TRAIN_CAMERA_COBEVT is its CoBEVT-only twin (no CoMoE, no FusionModule).
TRAIN_CAMERA = {
    **FULL,
    "encoder": encoder(128, 128),
    "fax": fax(128, 4, 32, [[16, 16], [16, 16], [32, 32]], [[2, 2], [2, 2], [4, 4]], 128, 128, 256, 256, 32, 32),
}
TRAIN_CAMERA_COBEVT = {k: v for k, v in TRAIN_CAMERA.items() if k not in ("comoe", "fusion_module")}


# The LiDAR track (docs/numerics.md section 10): HEAL's CoBEVT LiDAR model for DAIR-V2X
# (`lidar_cobevt.yaml`) with CoMoE and the FusionModule after the fusion. `lidar` holds HEAL's
# preprocess and `m1` arguments (ego_points_box: the sensor's own vehicle, whose points HEAL's
# loader removes for every agent); `fax_fusion` its `cobevt` arguments; `detection` its heads,
# anchors, direction bins and post-processing.
def lidar(lidar_range, voxel_size, max_points, max_voxel, pfn_filters, layer_nums, layer_strides, num_filters,
          upsample_strides, num_upsample_filter, shrink_dim):
    return {"lidar_range": [float(v) for v in lidar_range], "voxel_size": [float(v) for v in voxel_size],
            "max_points_per_voxel": max_points, "max_voxel": max_voxel,
            "ego_points_box": [-1.95, -1.1, 2.95, 1.1],
            "pillar_vfe": {"use_norm": True, "with_distance": False, "use_absolute_xyz": True,
                           "num_filters": [pfn_filters]},
            "point_pillar_scatter": {"num_features": pfn_filters},
            "backbone": {"layer_nums": list(layer_nums), "layer_strides": list(layer_strides),
                         "num_filters": list(num_filters), "upsample_strides": list(upsample_strides),
                         "num_upsample_filter": list(num_upsample_filter)},
            "shrink_header": {"kernal_size": [3], "stride": [2], "padding": [1], "dim": [shrink_dim],
                              "input_dim": sum(num_upsample_filter)}}


def detection(in_head, lidar_range, anchor_number=2, score_threshold=0.2, nms_thresh=0.15):
    return {"in_head": in_head, "anchor_number": anchor_number,
            "anchor_args": {"l": 3.9, "w": 1.6, "h": 1.56, "r": [0, 90], "feature_stride": 4},
            "dir_args": {"dir_offset": 0.7853, "num_bins": 2, "anchor_yaw": [0, 90]},
            "score_threshold": score_threshold, "nms_thresh": nms_thresh, "order": "hwl",
            "gt_range": [float(v) for v in lidar_range]}


DAIR_RANGE = [-102.4, -51.2, -3.5, 102.4, 51.2, 1.5]

# The published sizes (lidar_cobevt.yaml); the authors released no LiDAR CoMoE config: ours
# pools [256, 64, 128] dynamically 8/8 to [32, 8, 16] = 4096 values per slot, and its latent of
# 16 keeps the kernel generator (latent x C^2 x 9 = 9.4M weights) half the camera model's.
LIDAR_DAIR = {
    "max_cav": 2,
    "bev_shape": [64, 128],
    "com_range": 100.0,
    "lidar": lidar(DAIR_RANGE, [0.4, 0.4, 5], 32, 70000, 64, [3, 5, 8], [2, 2, 2], [64, 128, 256], [1, 2, 4],
                   [128, 128, 128], 256),
    "fax_fusion": {"input_dim": 256, "mlp_dim": 256, "agent_size": 2, "window_size": 4,
                   "dim_head": 32, "depth": 3, "mask": True, "drop_out": 0.1},
    "detection": detection(256, DAIR_RANGE),
    "comoe": comoe(256, 4096, 256, 16, "dynamic", 8, 8, "reflect", True, 1.0),
    "fusion_module": fusion_module(256, 256, 4),
}
LIDAR_DAIR_COBEVT = {k: v for k, v in LIDAR_DAIR.items() if k not in ("comoe", "fusion_module")}

# A small LiDAR model for the tests: 25.6 x 12.8 m at 0.4 m (64 x 32 pillars, at most 8 points
# and 300 pillars so that both caps bite), one conv a level, [16, 8, 16] maps; dynamic pool
# 4/4 -> [4, 2, 4] = 32 values per slot.
TINY_RANGE = [-12.8, -6.4, -3.5, 12.8, 6.4, 1.5]
TINY_LIDAR = {
    "max_cav": 2,
    "bev_shape": [8, 16],
    "com_range": 100.0,
    "lidar": lidar(TINY_RANGE, [0.4, 0.4, 5], 8, 300, 16, [1, 1, 1], [2, 2, 2], [8, 16, 32], [1, 2, 4],
                   [8, 8, 8], 16),
    "fax_fusion": {"input_dim": 16, "mlp_dim": 32, "agent_size": 2, "window_size": 4,
                   "dim_head": 8, "depth": 1, "mask": True, "drop_out": 0.0},
    "detection": detection(16, TINY_RANGE),
    "comoe": comoe(16, 32, 32, 8, "dynamic", 4, 4, "reflect", True, 0.75),
    "fusion_module": fusion_module(16, 16, 4),
}
