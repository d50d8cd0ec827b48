"""PyTorch reference of CoBEVMoE inference: the independent truth the Rust engine is tested against.

Module structure mirrors the official state_dict keys: CoBEVT's (docs/numerics.md sections 4, 5) and
the released CoBEVMoE's `comoe.*` and `fusion_module.*` (section 6), and the camera encoder's
`encoder.*` and `fax.*` (section 7, `encoder.py`). Written from the specification; computations run in float64 when the
goldens are made, so the stored expectations carry no float32 rounding of their own.
"""
