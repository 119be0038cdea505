"""Vision-language encoders (SigLIP, CLIP, ViLT) behind one call: images + instructions -> embeddings.

``load_encoder(model)`` accepts a built-in tiny name (``tiny-siglip``, ``tiny-clip``, ``tiny-vilt``), the
random-weight full-size ``so400m-random`` (speed measurements only), a local checkpoint directory, or a
Hugging Face hub id that is already in the local cache. Nothing here waits on the network: a hub id that is
not cached fails at once with :class:`ModelUnavailableError`, whose message says how to provide the weights.

Embeddings follow the paper: SigLIP and CLIP give L2(L2(image features) + L2(text features)); ViLT gives its
L2-normalised pooled output. Text is tokenized with ``padding="max_length"`` so that an instruction's
embedding never depends on what else is in the batch (the authors' ``padding=True`` made it so).

Where a model comes from (its name resolved, its device and dtype, its weights) is
vlnav.services.encoder.sources; this module holds the encoder and :func:`load_encoder`.
"""

from __future__ import annotations

import logging
import threading
import warnings
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from vlnav.common.errors import RuntimeFailure, UserError
from vlnav.common.fixed_calls import call_input, deterministic_torch
from vlnav.common.vocab import EMBEDDING_KINDS
from vlnav.services.encoder.config import GRAPHS, PREPROCESS, check_choice
from vlnav.services.encoder.sources import (
    ModelSource,
    _from_pretrained,
    batching_text,
    build_random_siglip,
    resolve,
    resolve_device,
    resolve_dtype,
    so400m_config,
    so400m_layers,
)

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

# Received images are read-only views of their message; torch_preprocess only reads them.
warnings.filterwarnings("ignore", message="The given NumPy array is not writable", category=UserWarning)

VILT_PATCH_SEED = 0
"""Seed of ViLT's patch-order draws in every call."""
TEXT_CACHE_SIZE = 4096
"""Instructions kept in the text-embedding cache (the task produces a few dozen distinct ones)."""


# --- the encoder -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PreparedImages:
    """Images already turned into model input by :meth:`Encoder.prepare_images` (so the service can do that
    off the model's path); ``encode`` takes them in place of the uint8 arrays they came from."""

    pixels: torch.Tensor
    """[N, 3, h, w] in the model's dtype, on its device."""
    source_shape: tuple[int, ...]
    """[H, W, 3] of the images they came from (one batch holds one image size)."""

    def __len__(self) -> int:
        return int(self.pixels.shape[0])


class Encoder:
    """A loaded model that turns uint8 RGB images and instructions into float32 embeddings.

    Thread-safe for one caller at a time per method (the service calls it from one thread); the text cache
    is guarded so that a benchmark thread may share it.
    """

    def __init__(
        self,
        source: ModelSource,
        net: Any,
        processor: Any,
        embedding_kind: str,
        device: str,
        dtype: torch.dtype,
        preprocess: str = "auto",
        graph: str = "auto",
        call_rows: int = 0,
    ) -> None:
        """``call_rows`` > 0 is the deterministic mode: every model call has exactly that many rows, in one
        memory layout (split, and padded: common.fixed_calls.call_input), so a row's embedding does not
        depend on which rows came with it (on a CPU a call of 1-5 rows rounds differently from a call of 6 or
        more). Checked at load; where the check fails the encoder falls back to one row per call (see
        :attr:`fallback`) instead of refusing to start."""
        check_choice("preprocess", preprocess, PREPROCESS)
        if isinstance(call_rows, bool) or not isinstance(call_rows, int) or call_rows < 0:
            raise UserError(f"call_rows must be a non-negative int, got {call_rows!r}")
        self.call_rows = call_rows
        self.fallback: str | None = None
        """Why the deterministic mode runs one row per call instead of ``call_rows`` (None: it does not)."""
        check_choice("graph", graph, GRAPHS)
        if graph == "auto":
            graph = "trace" if source.family != "vilt" and device == "cpu" else "eager"
        if graph == "trace" and source.family == "vilt":
            raise UserError("graph='trace' is not implemented for ViLT (its tower takes the text too); use eager")
        if preprocess == "auto":
            preprocess = "processor" if source.family == "vilt" else "torch"
        if preprocess == "torch" and source.family == "vilt":
            raise UserError("preprocess='torch' is not implemented for ViLT; use processor")
        self.preprocess = preprocess
        self.model = source.model
        self.family = source.family
        self.is_tiny = source.is_tiny
        self.description = source.description or source.model
        """How a report names the model (a kept model's label, else its id)."""
        self.embedding_kind = embedding_kind
        self.device = device
        self.dtype = dtype
        self._net = net
        self._processor = processor
        self._max_tokens = int(processor.tokenizer.model_max_length)
        self._text_cache: OrderedDict[str, torch.Tensor] = OrderedDict()
        self._lock = threading.Lock()
        self.text_cache_hits = 0
        self.text_cache_misses = 0
        self._traced: Any = self._trace_image_tower() if graph == "trace" and embedding_kind != "text" else None
        probe = self.encode(
            np.random.default_rng(0).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8),
            ["", "the target is the red ball which is to your left."],
        )
        if not np.isfinite(probe).all():
            # fp16 can overflow in deep towers; every consumer rejects non-finite embeddings, so fail here.
            raise UserError(
                f"{source.model} gives non-finite embeddings in {dtype} on {device}; try --dtype bfloat16 or float32"
            )
        self.dim = int(probe.shape[1])
        self.clear_text_cache()
        if call_rows:
            self._keep_row_independence()

    def __repr__(self) -> str:
        return (
            f"Encoder(model={self.model!r}, family={self.family}, embedding_kind={self.embedding_kind}, dim={self.dim}, "
            f"device={self.device}, dtype={str(self.dtype).removeprefix('torch.')}, preprocess={self.preprocess}, "
            f"graph={self.graph}, tiny={self.is_tiny})"
        )

    # public -------------------------------------------------------------------------------------------

    @property
    def image_size_px(self) -> int:
        """Side of the square input the model sees after preprocessing (its processor's size)."""
        size = self._processor.image_processor.size
        side = getattr(size, "height", None) or getattr(size, "shortest_edge", None)
        if side is None and isinstance(size, dict):
            side = size.get("height") or size.get("shortest_edge")
        assert side is not None  # every image processor of the three families has one of them
        return int(side)

    @property
    def graph(self) -> str:
        """trace when the image tower runs traced, eager otherwise (asked for, or the trace did not match).

        eager runs transformers' Python modules op by op; trace is torch.jit.trace of the tower at load time,
        checked against eager, after which the whole forward runs in C++ without the GIL, so another thread
        of the process (the encoder service's decoder) no longer stalls it between ops: on a CPU the tiny
        model's call of 32 images went from 10.6-11.3 to 7.6-7.8 ms with a decoding thread beside it (8.3-9.0
        to 7.8-8.3 ms alone). ``graph="auto"`` traces SigLIP and CLIP on a CPU and stays eager elsewhere
        (ViLT's tower takes text too; on a GPU the ops are asynchronous and the gain is not measured)."""
        return "trace" if self._traced is not None else "eager"

    def encode(
        self, images: np.ndarray | Sequence[np.ndarray | PreparedImages] | None, texts: Sequence[str] | None
    ) -> np.ndarray:
        """Embeddings [N, dim] float32 of N images [N, H, W, 3] uint8 and N instructions.

        ``images`` may also be a list of such arrays of one image size (the rows of several obs batches, taken
        as they are: no copy to put them together), each possibly already through :meth:`prepare_images`.
        ``embedding_kind="image"`` needs only images, ``embedding_kind="text"`` only texts; joint needs both, one text per image.
        """
        import torch

        if isinstance(images, np.ndarray):
            images = [images]
        n = self._check_inputs(images, texts)
        # _check_inputs refused a missing half that the family and kind need, so the empty defaults are unused.
        chunks, words = images or [], list(texts or [])
        with torch.inference_mode():
            if self.family == "vilt":
                out = self._vilt(chunks, words)
            elif self.embedding_kind == "image":
                out = _l2(self._image_features(chunks))
            elif self.embedding_kind == "text":
                out = self._text_features(words)
            else:
                out = _l2(_l2(self._image_features(chunks)) + self._text_features(words))
            result = out.float().cpu().numpy()
        assert result.shape[0] == n
        return result

    @property
    def batching(self) -> str:
        """How rows reach the model, as a report states it."""
        return batching_text(self.call_rows, self.fallback)

    def _keep_row_independence(self) -> None:
        """Probe that a row gives the same bits alone, in a call of 3 and in a full call. Where calls of
        ``call_rows`` rows do not keep that on this device, fall back to one row per call, which does
        whatever the hardware (each row is then a call of its own), and say so in one line."""
        why = self._row_dependence()
        if why is None:
            return
        if self.call_rows == 1:
            raise RuntimeFailure(
                f"{self.model}: {why}, even with one row per model call; not deterministic on {self.device}"
            )
        self.fallback = f"calls of {self.call_rows} rows were not row-independent on this {self.device}: {why}"
        log.warning(
            "%s: %s; falling back to one row per model call (deterministic on any CPU, slower)",
            self.model,
            self.fallback,
        )
        self.call_rows = 1
        again = self._row_dependence()
        if again is not None:
            raise RuntimeFailure(
                f"{self.model}: {again}, even with one row per model call; not deterministic on {self.device}"
            )

    def _row_dependence(self) -> str | None:
        """None when a probe row's embedding is the same alone, in a call of 3 and in a call of more rows
        than ``call_rows``; else what differed."""
        rng = np.random.default_rng(2)
        n = max(self.call_rows + 1, 3)
        images = rng.integers(0, 256, (n, 48, 48, 3), dtype=np.uint8)
        texts = [f"the {c} ball is to your left." for c in ("red", "green", "blue")] * n
        full = self.encode(images, texts[:n])
        self.clear_text_cache()
        for rows in (1, 3):
            part = self.encode(images[:rows], texts[:rows])
            self.clear_text_cache()
            if not np.array_equal(part, full[:rows]):
                diff = float(np.abs(part - full[:rows]).max())
                return f"a row's {self.embedding_kind} embedding differs by up to {diff:.1e} between a call of {rows} and of {n} rows"
        return None

    def _fixed_calls(self, n: int, fn: Any) -> torch.Tensor:
        """``fn(start, stop, pad)`` -> features of rows start..stop followed by ``pad`` blank rows: one call of
        all ``n`` rows, or in the deterministic mode calls of exactly ``call_rows`` rows."""
        import torch

        if not self.call_rows:
            return fn(0, n, 0)
        parts = []
        for start in range(0, n, self.call_rows):
            stop = min(start + self.call_rows, n)
            parts.append(fn(start, stop, self.call_rows - (stop - start))[: stop - start])
        return torch.cat(parts)

    def prepare_images(self, images: np.ndarray) -> np.ndarray | PreparedImages:
        """The preprocessing part of :meth:`encode` for one uint8 array [N, H, W, 3], done now: with torch
        preprocessing, the model-ready pixels (the same values ``encode`` would compute; the ops release the
        GIL, so another thread can run them while the model runs); with the checkpoint's processor, the
        images unchanged. Raises ValueError for arrays ``encode`` would refuse."""
        self._check_chunk(images, _chunk_size(images))
        if self.preprocess != "torch":
            return images
        import torch

        with torch.inference_mode():
            pixels = torch_preprocess(images, self._processor.image_processor, self.device, self.dtype)
        return PreparedImages(pixels, tuple(images.shape[1:]))

    def clear_text_cache(self) -> None:
        with self._lock:
            self._text_cache.clear()
            self.text_cache_hits = self.text_cache_misses = 0

    # helpers ------------------------------------------------------------------------------------------

    def _check_inputs(self, images: Sequence[np.ndarray | PreparedImages] | None, texts: Sequence[str] | None) -> int:
        needs_images = self.embedding_kind != "text" or self.family == "vilt"
        needs_texts = self.embedding_kind != "image" or self.family == "vilt"
        n = None
        if needs_images:
            if not images:
                raise ValueError("images must be a non-empty uint8 array [N, H, W, 3], got none")
            size = _chunk_size(images[0])
            for chunk in images:
                self._check_chunk(chunk, size)
            n = sum(len(chunk) for chunk in images)
        if needs_texts:
            if texts is None or isinstance(texts, str) or not all(isinstance(t, str) for t in texts):
                raise ValueError(f"texts must be a list of strings, got {type(texts).__name__}")
            if n is not None and len(texts) != n:
                raise ValueError(f"{len(texts)} texts for {n} images: need one instruction per image")
            n = len(texts)
        if not n:
            raise ValueError("nothing to encode")
        return n

    def _check_chunk(self, chunk: Any, size: tuple[int, ...] | None) -> None:
        if isinstance(chunk, PreparedImages):
            if chunk.source_shape != size:
                raise ValueError(f"images must be of one size, got {chunk.source_shape} and {size}")
            return
        if (
            not isinstance(chunk, np.ndarray)
            or chunk.dtype != np.uint8
            or chunk.ndim != 4
            or chunk.shape[3] != 3
            or chunk.shape[0] == 0
            or chunk.shape[1:] != size
        ):
            got = (chunk.dtype, chunk.shape) if isinstance(chunk, np.ndarray) else type(chunk).__name__
            raise ValueError(f"images must be non-empty uint8 arrays [N, H, W, 3] of one size, got {got}")

    def _pixels(self, images: Sequence[np.ndarray | PreparedImages]) -> dict[str, Any]:
        if self.preprocess == "torch":
            import torch

            parts = [
                c.pixels
                if isinstance(c, PreparedImages)
                else torch_preprocess(c, self._processor.image_processor, self.device, self.dtype)
                for c in images
            ]
            return {"pixel_values": parts[0] if len(parts) == 1 else torch.cat(parts)}
        arrays = [c for c in images if not isinstance(c, PreparedImages)]
        if len(arrays) < len(images):
            raise ValueError("prepared images need preprocess='torch'")
        batch = self._processor.image_processor(images=[img for chunk in arrays for img in chunk], return_tensors="pt")
        return {
            k: v.to(self.device, dtype=self.dtype if v.is_floating_point() else v.dtype, non_blocking=True)
            for k, v in batch.items()
        }

    def _tokens(self, texts: list[str]) -> dict[str, Any]:
        # max_length, not True: a text's tokens (and so its embedding) must not depend on the batch.
        batch = self._processor.tokenizer(
            texts, padding="max_length", truncation=True, max_length=self._max_tokens, return_tensors="pt"
        )
        return {k: v.to(self.device) for k, v in batch.items()}

    def _image_features(self, images: Sequence[np.ndarray | PreparedImages]) -> torch.Tensor:
        pixels = self._pixels(images)
        values = pixels["pixel_values"]

        def call(start: int, stop: int, pad: int) -> torch.Tensor:
            # call_input in the deterministic mode: one layout for padded and full chunks alike (the
            # preprocessed pixels are channels-last views; a padded chunk would be contiguous NCHW).
            x = call_input(values[start:stop], stop - start + pad) if self.call_rows else values[start:stop]
            if self._traced is not None:
                return self._traced(x)
            return _features(self._net.get_image_features(**{**pixels, "pixel_values": x}))

        return self._fixed_calls(len(values), call)

    def _trace_image_tower(self) -> Any:
        """The image tower traced with torch.jit.trace, or None (with a warning) if it does not give eager's
        features on fresh inputs of other batch sizes (a trace records one path through the Python code)."""
        import torch

        rng = np.random.default_rng(1)
        tower = _image_tower(self._net).eval()

        def pixels(n: int) -> torch.Tensor:
            return self._pixels([rng.integers(0, 256, (n, 48, 64, 3), dtype=np.uint8)])["pixel_values"]

        try:
            with torch.inference_mode(), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # TracerWarnings about Python values recorded as constants
                traced = torch.jit.trace(tower, (pixels(2),), check_trace=False, strict=False)
                for n in (1, 3):
                    x = pixels(n)
                    want, got = tower(x), traced(x)
                    tol = 1e-5 if self.dtype == torch.float32 else 1e-2
                    if got.shape != want.shape or not torch.allclose(got, want, atol=tol, rtol=tol):
                        raise ValueError(f"traced features differ from eager at batch {n}")
        except (RuntimeError, ValueError) as exc:
            log.warning("%s: tracing the image tower failed (%s); running it eagerly", self.model, exc)
            return None
        return traced

    def _text_features(self, texts: list[str]) -> torch.Tensor:
        """L2-normalised float32 text features, each distinct string computed once and then cached."""
        import torch

        with self._lock:
            missing = list(dict.fromkeys(t for t in texts if t not in self._text_cache))
            self.text_cache_hits += len(texts) - len(missing)
            self.text_cache_misses += len(missing)
        if missing:

            def call(start: int, stop: int, pad: int) -> torch.Tensor:
                tokens = self._tokens(missing[start:stop] + [""] * pad)
                if self.family == "siglip":
                    # SigLIP's text tower was trained without an attention mask (pad tokens attended).
                    tokens.pop("attention_mask", None)
                return _features(self._net.get_text_features(**tokens))

            fresh = _l2(self._fixed_calls(len(missing), call).float())
            with self._lock:
                for text, row in zip(missing, fresh, strict=True):
                    self._text_cache[text] = row
                while len(self._text_cache) > TEXT_CACHE_SIZE:
                    self._text_cache.popitem(last=False)
        with self._lock:
            rows = [self._text_cache.get(t) for t in texts]
        cached = [r for r in rows if r is not None]
        if len(cached) < len(rows):  # evicted between the two steps by a huge batch: compute directly
            return _l2(_features(self._net.get_text_features(**self._tokens(texts))).float())
        return torch.stack(cached)

    def _vilt(self, images: Sequence[np.ndarray | PreparedImages], texts: list[str]) -> torch.Tensor:
        import torch

        inputs = {**self._tokens(texts), **self._pixels(images)}

        def call(start: int, stop: int, pad: int) -> torch.Tensor:
            # Every input (tokens, masks, pixels) of one call in one shape and layout.
            part = {
                k: call_input(v[start:stop], stop - start + pad) if self.call_rows else v[start:stop]
                for k, v in inputs.items()
            }
            # ViLT orders (and past max_image_length samples) its image patches with torch.multinomial, even
            # in eval mode: a fixed seed per call makes a call's patch order the same every time; the draws
            # still follow a row's place in the call, hence one row per call (VILT_CALL_ROWS).
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(VILT_PATCH_SEED)
                return self._net(**part).pooler_output.float()

        return _l2(self._fixed_calls(len(texts), call))


def _image_tower(model: Any) -> torch.nn.Module:
    """``get_image_features`` as a module that returns a tensor, for torch.jit.trace."""
    import torch

    class ImageTower(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = model

        def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
            return _features(self.model.get_image_features(pixel_values=pixel_values))

    return ImageTower()


def _chunk_size(chunk: Any) -> tuple[int, ...] | None:
    """[H, W, 3] of the images in a chunk (prepared or not); None for what is not an image array."""
    if isinstance(chunk, PreparedImages):
        return chunk.source_shape
    return tuple(chunk.shape[1:]) if isinstance(chunk, np.ndarray) else None


def torch_preprocess(images: np.ndarray, image_processor: Any, device: str, dtype: torch.dtype) -> torch.Tensor:
    """What a SigLIP/CLIP image processor does, as tensor ops on ``device``: [N,H,W,3] uint8 -> [N,3,h,w].

    On a CPU the resize runs on uint8, as PIL's does: torch's antialiased uint8 bicubic kernel rounds the
    same way, so the pixels equal the processor's. On other devices (no uint8 kernel) it resizes in float
    and differs by PIL's rounding to uint8 after the resize (at most about 1/255 per pixel).
    """
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(np.ascontiguousarray(images)).to(device, non_blocking=True).permute(0, 3, 1, 2)
    size, h, w = image_processor.size, x.shape[2], x.shape[3]
    if getattr(size, "height", None) and getattr(size, "width", None):
        out_hw = (int(size.height), int(size.width))
    else:
        edge = int(size.shortest_edge)
        scale = edge / min(h, w)
        out_hw = (edge, max(edge, int(w * scale))) if h <= w else (max(edge, int(h * scale)), edge)
    if image_processor.do_resize and out_hw != (h, w):
        # PIL's BICUBIC filter (resample=3) downsamples with antialiasing; so does this.
        if x.device.type == "cpu":
            x = F.interpolate(x, size=out_hw, mode="bicubic", antialias=True, align_corners=False)
        else:
            x = F.interpolate(x.float(), size=out_hw, mode="bicubic", antialias=True, align_corners=False).clamp_(
                0, 255
            )
    crop = getattr(image_processor, "crop_size", None)
    if getattr(image_processor, "do_center_crop", False) and crop is not None:
        ch, cw = int(crop.height), int(crop.width)
        top, left = max(0, (x.shape[2] - ch) // 2), max(0, (x.shape[3] - cw) // 2)
        x = x[:, :, top : top + ch, left : left + cw]
    x = x.float() * float(image_processor.rescale_factor)
    mean = torch.tensor(image_processor.image_mean, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(image_processor.image_std, device=x.device).view(1, 3, 1, 1)
    return ((x - mean) / std).to(dtype)


def _features(out: Any) -> torch.Tensor:
    # transformers 5 returns a model output (pooled features in pooler_output); 4.x returned the tensor.
    pooled = getattr(out, "pooler_output", None)
    return (pooled if pooled is not None else out).float()


def _l2(x: torch.Tensor) -> torch.Tensor:
    import torch

    return torch.nn.functional.normalize(x.float(), p=2.0, dim=-1)


# --- loading -----------------------------------------------------------------------------------------------


def load_encoder(
    model: str,
    device: str = "cpu",
    dtype: str | None = None,
    embedding_kind: str = "joint",
    preprocess: str = "auto",
    graph: str = "auto",
    call_rows: int = 0,
) -> Encoder:
    """Load ``model`` (tiny name, so400m-random, directory or cached hub id) as an :class:`Encoder`.

    ``embedding_kind`` is one of common.vocab.EMBEDDING_KINDS. Raises ModelUnavailableError when the
    weights are not available locally (fast, no network) and UserError for a bad kind, device or dtype. ViLT
    only has a joint embedding.
    """
    check_choice("embedding_kind", embedding_kind, EMBEDDING_KINDS)
    source = resolve(model)
    if source.family == "vilt" and embedding_kind != "joint":
        raise UserError(
            f"ViLT fuses image and text in one stream: only embedding_kind='joint' exists, got {embedding_kind!r}"
        )
    device = resolve_device(device)
    if call_rows:
        deterministic_torch(device)
    torch_dtype = resolve_dtype(dtype, device)
    if source.path is None:
        net, processor = build_random_siglip(so400m_config(so400m_layers(source.model)), device, torch_dtype)
    else:
        net, processor = _from_pretrained(source, device, torch_dtype)
    encoder = Encoder(source, net, processor, embedding_kind, device, torch_dtype, preprocess, graph, call_rows)
    log.info("loaded %r", encoder)
    return encoder
