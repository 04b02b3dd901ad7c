"""The glass segmenter of the nav loop: a GlassFormer (or RGB-only) model behind a numpy interface.

Preprocessing follows the weights' card: colour order, scale, mean/std, and an input size that the
image is resized to keeping its aspect ratio, each side a multiple of 32 (the radar prior with
nearest-neighbour); or, for the original weights (card ``resize: letterbox``), as the original trained
them: the longest side to the input size and the rest zero-padded, centred. Logits are resized back
to the image (the padding cut off first) and thresholded at the logit of the probability threshold
(the same mask as a sigmoid then the threshold, without the sigmoid). Two backends run the same
graph: PyTorch, and ONNX Runtime on a file from ``export_onnx``.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from glassnav.config import MASK_THRESHOLD
from glassnav.errors import InputError, MissingExtraError, ModelError

log = logging.getLogger("glassnav")

DEFAULT_MODEL = "glassformer_b0_fast"
WEIGHTS_KEY = "glassnav.weights_sha256"  # ONNX metadata: the digest of the weights file it was exported from


def models_dir() -> Path:
    """Where shipped weights live: the repository's models/ folder (or $GLASSNAV_MODELS)."""
    return Path(os.environ.get("GLASSNAV_MODELS", Path(__file__).resolve().parents[1] / "models"))


def resolve_model_path(path: str) -> Path | None:
    """"default" -> the shipped model (None when not there); "" / "none" -> None; else the path."""
    if path in ("", "none", None):
        return None
    if path == "default":
        p = models_dir() / f"{DEFAULT_MODEL}.safetensors"
        return p if p.is_file() else None
    p = Path(path)
    if not p.exists():
        raise ModelError(f"{p}: no such model file")
    return p


def network_size(height: int, width: int, input_hw: tuple[int, int]) -> tuple[int, int]:
    """(H, W) for the network: the image's aspect ratio, about the card's pixel count, multiples of 32.
    A side below 32 becomes 32 and the other side keeps the pixel count (a 4000 x 10 strip gets
    1536 x 32 at 192 x 256, not 4448 x 32)."""
    budget = input_hw[0] * input_hw[1]
    scale = math.sqrt(budget / (height * width))
    h, w = round(height * scale / 32) * 32, round(width * scale / 32) * 32
    longest = max(32, round(budget / 32 / 32) * 32)  # the other side when one is 32
    if h < 32:
        h, w = 32, max(32, min(w, longest))
    if w < 32:
        h, w = max(32, min(h, longest)), 32
    return h, w


#: How a card's ``resize`` fits an image to the network: "keep_aspect" (the default: ``network_size``)
#: or "letterbox" (the longest side to the input size, zero padding around, centred).
RESIZE_MODES = ("keep_aspect", "letterbox")


@dataclass(frozen=True)
class NetworkView:
    """Where an image lies in the network's input: its size (H, W) and the box (top, left, H, W) the
    resized image fills; the rest is zero padding."""

    size_hw: tuple[int, int]
    box: tuple[int, int, int, int]

    def place(self, image: np.ndarray, resize) -> np.ndarray:
        """``image`` resized by ``resize(image, (h, w))`` into the box, zeros around it."""
        top, left, h, w = self.box
        inner = resize(image, (h, w))
        if (h, w) == self.size_hw:
            return inner
        out = np.zeros(self.size_hw + image.shape[2:], image.dtype)
        out[top:top + h, left:left + w] = inner
        return out

    def crop(self, logits):
        """The box of network-sized maps (..., H, W): what lies on the image."""
        top, left, h, w = self.box
        return logits[..., top:top + h, left:left + w]


def network_view(height: int, width: int, card: dict, size_hw: tuple[int, int] | None = None) -> NetworkView:
    """How an image of ``height`` x ``width`` enters the network of ``card`` (``size_hw`` replaces the
    card's input size)."""
    target = tuple(int(v) for v in (size_hw or card["input_size"]))
    if card.get("resize", "keep_aspect") == "letterbox":
        scale = min(target[0] / height, target[1] / width)
        h, w = max(1, round(height * scale)), max(1, round(width * scale))
        return NetworkView(target, ((target[0] - h) // 2, (target[1] - w) // 2, h, w))
    h, w = network_size(height, width, target)
    return NetworkView((h, w), (0, 0, h, w))


@dataclass
class SegmenterConfig:
    backend: str = "torch"  # "torch" or "onnx"
    threads: int = 2
    threshold: float = MASK_THRESHOLD


class Segmenter:
    """``segmenter(rgb, radar_prior) -> bool mask``; ``probabilities`` gives the sigmoid map."""

    def __init__(self, model, card: dict, config: SegmenterConfig | None = None, onnx_path: Path | None = None):
        self.card, self.config = card, config or SegmenterConfig()
        self.uses_radar = bool(card.get("radar", True))
        self._model, self._session = model, None
        if self.config.backend == "onnx":
            self._session = _onnx_session(onnx_path, self.config.threads)
        elif self.config.backend == "torch":
            import torch

            torch.set_num_threads(self.config.threads)
            self._model.eval()
        else:
            raise ModelError(f"segmenter backend must be 'torch' or 'onnx', got {self.config.backend!r}")

    @classmethod
    def from_file(cls, path: str | os.PathLike, config: SegmenterConfig | None = None) -> "Segmenter":
        from glassnav.model import load_card, load_model

        path = Path(path)
        config = config or SegmenterConfig()
        model = load_model(path)
        card = _card_for(path, model, load_card)
        onnx_path = path.with_suffix(".onnx") if config.backend == "onnx" else None
        if onnx_path is not None and not onnx_path.is_file():
            raise ModelError(f"{onnx_path}: no ONNX graph; make it with `glassnav export-onnx {path}`")
        segmenter = cls(model, card, config, onnx_path)
        if segmenter._session is not None:
            _check_graph_matches(segmenter._session, onnx_path, path)
        return segmenter

    def preprocess(self, rgb: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """uint8 (H, W, 3) RGB and the (H, W) prior -> float32 (1, 3, h, w) and (1, 1, h, w) network
        inputs. The prior is binary: bool, or nonzero integers (a 0/255 mask file), or floats >= 0.5."""
        if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise InputError(f"rgb: expected a uint8 (H, W, 3) array, got {_describe(rgb)}")
        if min(rgb.shape[:2]) < 1:
            raise InputError(f"rgb: expected an image of at least 1 x 1 pixels, got {rgb.shape}")
        if not isinstance(prior, np.ndarray) or prior.shape != rgb.shape[:2]:
            raise InputError(f"radar_prior: expected a {rgb.shape[:2]} array, got {_describe(prior)}")
        if prior.dtype.kind not in "biuf":
            raise InputError(f"radar_prior: expected bool, integer or float values, got {prior.dtype}")
        prior = prior >= 0.5 if prior.dtype.kind == "f" else prior != 0
        view = network_view(rgb.shape[0], rgb.shape[1], self.card)
        image = view.place(rgb, resize_rgb).astype(np.float32)
        if self.card.get("rgb_order", "rgb") == "bgr":
            image = image[..., ::-1]
        image *= np.float32(self.card.get("scale", 1 / 255))
        if self.card.get("mean") is not None:
            image = (image - np.asarray(self.card["mean"], np.float32)) / np.asarray(self.card["std"], np.float32)
        mask = view.place(prior.astype(np.uint8), resize_mask).astype(np.float32)
        return np.ascontiguousarray(image.transpose(2, 0, 1)[None]), mask[None, None]

    def logits(self, rgb_t: np.ndarray, mask_t: np.ndarray) -> np.ndarray:
        """Network inputs -> (h, w) float32 logits at the network's size."""
        if self._session is not None:
            names = [i.name for i in self._session.get_inputs()]
            feeds = {names[0]: rgb_t, **({names[1]: mask_t} if len(names) > 1 else {})}
            return self._session.run(None, feeds)[0][0, 0]
        import torch

        with torch.inference_mode():
            out = self._model(torch.from_numpy(rgb_t), torch.from_numpy(mask_t))
        return out[0, 0].numpy()

    def image_logits(self, rgb: np.ndarray, prior: np.ndarray) -> np.ndarray:
        """(H, W) float32 logits at the image size (the padding of a letterbox cut off first)."""
        logits = self.logits(*self.preprocess(rgb, prior))
        logits = np.ascontiguousarray(network_view(rgb.shape[0], rgb.shape[1], self.card).crop(logits))
        return cv2.resize(logits, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_LINEAR)

    def probabilities(self, rgb: np.ndarray, prior: np.ndarray) -> np.ndarray:
        """(H, W) float32 glass probability at the image size."""
        return (1.0 / (1.0 + np.exp(-self.image_logits(rgb, prior)))).astype(np.float32)

    def __call__(self, rgb: np.ndarray, radar_prior: np.ndarray) -> np.ndarray:
        # sigmoid(x) >= t exactly where x >= log(t / (1 - t)): the mask needs no sigmoid.
        logits = self.image_logits(rgb, radar_prior)
        t = self.config.threshold
        if t <= 0.0:
            return np.ones(logits.shape, bool)
        if t >= 1.0:
            return np.zeros(logits.shape, bool)
        return logits >= np.float32(math.log(t / (1.0 - t)))


def resize_rgb(rgb: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Area averaging when shrinking (no aliasing), bilinear otherwise: the same in training,
    evaluation and the nav loop."""
    h, w = size_hw
    if rgb.shape[:2] == (h, w):
        return rgb
    shrink = h <= rgb.shape[0] and w <= rgb.shape[1]
    return cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def resize_mask(mask: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Nearest neighbour: a binary mask stays binary."""
    h, w = size_hw
    if mask.shape[:2] == (h, w):
        return mask
    return cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST)


def _describe(value) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} {value.shape}"
    return type(value).__name__


def _card_for(path: Path, model, load_card) -> dict:
    """The card beside ``path``, else (none there: an original ``.pt``) the model's default card. A
    card that is there but malformed is a ModelError, never silently replaced by the default."""
    card = load_card(path, missing_ok=True)
    return card if card is not None else dict(getattr(model, "default_card", {}))


def _onnx_session(path: Path | None, threads: int):
    try:
        import onnxruntime as ort
    except ImportError:
        raise MissingExtraError("onnxruntime", "onnx") from None
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def export_graph(model, rgb, mask, out: Path, metadata: dict[str, str] | None = None,
                 check: Callable[[Path], None] | None = None) -> Path:
    """The classic ONNX exporter (opset 17) with a dynamic image size, written atomically to ``out``;
    ``metadata`` goes into the graph's metadata_props. ``check(temp_path)`` runs on the finished graph
    before it replaces ``out``: a graph that fails it leaves ``out`` as it was. No temp file is left."""
    import torch

    tmp = out.with_name(f".{out.name}.tmp")
    try:
        torch.onnx.export(model, (rgb, mask), str(tmp), input_names=["rgb", "radar_mask"], output_names=["logits"],
                          dynamic_axes={"rgb": {2: "h", 3: "w"}, "radar_mask": {2: "h", 3: "w"},
                                        "logits": {2: "h", 3: "w"}}, opset_version=17, dynamo=False)
        if metadata:
            import onnx

            graph = onnx.load(str(tmp))
            for key, value in metadata.items():
                graph.metadata_props.add(key=key, value=value)
            onnx.save(graph, str(tmp))
        if check is not None:
            check(tmp)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


def weights_digest(path: Path) -> str:
    """SHA-256 of a weights file: an ONNX graph exported from it carries it (WEIGHTS_KEY)."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _check_graph_matches(session, onnx_path: Path, weights: Path) -> None:
    """ModelError if the graph was exported from other weights than ``weights`` (retrained since)."""
    recorded = session.get_modelmeta().custom_metadata_map.get(WEIGHTS_KEY)
    if recorded is None:
        log.warning("%s: records no weights digest, so it cannot be checked against %s; export it again "
                    "with `glassnav export-onnx %s`", onnx_path, weights, weights)
    elif recorded != weights_digest(weights):
        raise ModelError(f"{onnx_path}: exported from other weights than {weights} (changed since); "
                         f"run `glassnav export-onnx {weights}` again")


def export_onnx(path: str | os.PathLike, out: str | os.PathLike | None = None, check: bool = True) -> tuple[Path, float]:
    """Export a model file to ONNX (opset 17, dynamic image size) beside it; returns the path and the
    max abs logit difference to PyTorch on a test input (raises ModelError above 1e-4)."""
    import torch

    from glassnav.model import load_card, load_model

    path = Path(path)
    from glassnav.exports import check_output_file, write_json

    out = check_output_file(out if out else path.with_suffix(".onnx"), ".onnx", "--out")
    model = load_model(path).eval()
    card = _card_for(path, model, load_card)
    h, w = card["input_size"]
    rng = np.random.default_rng(0)
    rgb = torch.from_numpy(rng.random((1, 3, h, w), dtype=np.float32))
    mask = torch.from_numpy((rng.random((1, 1, h, w)) > 0.5).astype(np.float32))
    diff = 0.0

    def matches_torch(graph: Path) -> None:
        nonlocal diff
        session = _onnx_session(graph, 2)
        feeds = {i.name: v for i, v in zip(session.get_inputs(), (rgb.numpy(), mask.numpy()))}
        onnx_logits = session.run(None, feeds)[0]
        with torch.inference_mode():
            diff = float(np.abs(onnx_logits - model(rgb, mask).numpy()).max())
        if not diff <= 1e-4:  # NaN fails too
            raise ModelError(f"{out}: ONNX logits differ from PyTorch by {diff:.2e} (> 1e-4); "
                             f"the graph was not written")

    export_graph(model, rgb, mask, out, {WEIGHTS_KEY: weights_digest(path)}, matches_torch if check else None)
    card_path = out.with_suffix(".json")
    if not card_path.exists():  # never over a file of the user's
        write_json(card_path, card)
    return out, diff
