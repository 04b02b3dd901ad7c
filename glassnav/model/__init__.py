"""Glass segmentation networks: GlassFormer (RGB + radar prior), its RGB-only SegFormer baseline, and the
original code's RGB-only baseline (transformers' SegFormer head, ``SegFormerHF``).

    model = create_model("glassformer_b0_fast")        # or load_model("models/x.safetensors")
    logits = model(rgb, radar_mask)                    # (B, 3, H, W), (B, 1, H0, W0) -> (B, 1, H, W)
    save_model(model, "models/x.safetensors", {"trained_on": "..."})

``model.default_card`` says how to preprocess images for it (size, colour order, scale, mean/std).
Importing this package imports torch.
"""

from glassnav.model.checkpoint import load_card, load_model, save_model
from glassnav.model.glassformer import (GlassFormer, RadarAttention, SegFormerRGB, create_model, list_models,
                                        register_model)
from glassnav.model.mit import MIT_VARIANTS, MixTransformer
from glassnav.model.segformer_hf import SegFormerHF

__all__ = ["GlassFormer", "MIT_VARIANTS", "MixTransformer", "RadarAttention", "SegFormerHF", "SegFormerRGB", "create_model",
           "list_models", "load_card", "load_model", "register_model", "save_model"]
