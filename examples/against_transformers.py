"""Compare glassnav's SegFormerHF with transformers' SegformerForSemanticSegmentation (one label), the
original code's RGB-only baseline: random weights and BatchNorm statistics, the state_dict saved as the
original saves it, loaded with glassnav.load_model, logits compared on random images.

Needs transformers (not a glassnav dependency): ``pip install transformers`` in a separate environment
with glassnav, then ``python examples/against_transformers.py``. No download: the models are built from
configs.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch
import torch.nn.functional as F

#: MiT-B0 and B2 as transformers' published configs define them.
CONFIGS = {"b0": dict(hidden_sizes=[32, 64, 160, 256], depths=[2, 2, 2, 2], decoder_hidden_size=256),
           "b2": dict(hidden_sizes=[64, 128, 320, 512], depths=[3, 4, 6, 3], decoder_hidden_size=768)}


def reference_model(encoder: str, logit_scale: float, seed: int):
    from transformers import SegformerConfig, SegformerForSemanticSegmentation

    torch.manual_seed(seed)
    model = SegformerForSemanticSegmentation(SegformerConfig(num_labels=1, **CONFIGS[encoder])).eval()
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.5, 0.5)
                module.running_var.uniform_(0.5, 2.0)
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.2, 0.2)
        model.decode_head.classifier.weight.mul_(logit_scale)  # logits of a trained model's size
    return model


def compare(encoder: str, shapes: list[tuple[int, ...]], logit_scale: float = 300.0, seed: int = 0) -> list[dict]:
    import glassnav

    reference = reference_model(encoder, logit_scale, seed)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "baseline.pt"
        torch.save(reference.state_dict(), path)
        ours = glassnav.load_model(path)
    rows = []
    for shape in shapes:
        rgb = torch.rand(*shape)
        with torch.inference_mode():
            logits = reference(pixel_values=rgb).logits
            expected = F.interpolate(logits, size=shape[-2:], mode="bilinear", align_corners=False)
            got = ours(rgb)
        rows.append({"encoder": encoder, "variant": ours.default_card["variant"], "shape": shape,
                     "max_abs_diff": float((got - expected).abs().max()),
                     "max_abs_logit": float(expected.abs().max())})
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    import transformers

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = [r for enc in CONFIGS for r in compare(enc, [(1, 3, 64, 96), (2, 3, 67, 101)])]
    print(f"transformers {transformers.__version__}, torch {torch.__version__}")
    print("| encoder | glassnav variant | input | max abs difference | max abs logit |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['encoder']} | {r['variant']} | {r['shape']} | {r['max_abs_diff']:.2e} | {r['max_abs_logit']:.1f} |")
    return rows


if __name__ == "__main__":
    main()
