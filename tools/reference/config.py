"""The model configs we export: a tiny one for fast tests and the full OPV2V one."""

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
    "dmoe": {"latent_dim": 32, "channel_attention": True, "norm": True},
}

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
    "dmoe": {"latent_dim": 128, "channel_attention": True, "norm": True},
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
    "dmoe": {"latent_dim": 4, "channel_attention": True, "norm": True},
}
