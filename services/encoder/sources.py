"""Where an encoder's model comes from, decided and fetched before :class:`Encoder` is built: the source of a
model name (a built-in tiny name, a kept model, the random-weight ``so400m-random``, a local checkpoint
directory, or a Hugging Face hub id already in the local cache), its device and dtype, and its weights
(``from_pretrained``, or the full-size SigLIP with seeded random weights). Nothing here waits on the network: a
hub id that is not cached fails at once with :class:`ModelUnavailableError`, whose message says how to provide
the weights. vlnav.services.encoder.backends holds the encoder and ``load_encoder``, which puts these together.
"""

from __future__ import annotations

import json
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vlnav.common.errors import UserError
from vlnav.services.encoder import kept, tiny
from vlnav.services.encoder.config import check_device

if TYPE_CHECKING:
    import torch
    from transformers import PreTrainedModel

log = logging.getLogger(__name__)

FAMILIES = ("siglip", "clip", "vilt")
SO400M_RANDOM = "so400m-random"
"""Full-size SigLIP So400M/14-384 architecture with seeded random weights: the real speed, no download."""
SO400M_LAYERS = 27
"""Layers of each So400M tower; ``so400m-random-L<n>`` keeps the first n (real widths, input and 1152-dim
embedding, n/27 of the compute and weights): the full-size path through the services at a speed a CPU test
or a short pipeline can afford."""
FULL_SIZE_CALL_ROWS = 1
"""Rows of every model call of an So400M-size model on a CPU in the deterministic mode (instead of
--max-batch): one image costs seconds there, and the live rows of a short run (1-2 envs per step) padded to 32 would
cost 16-32x; calls of one row pad nothing and are as deterministic (docs/encoder.md, the full-size path)."""
VILT_CALL_ROWS = 1
"""Rows of every ViLT call in the deterministic mode: its patch order is drawn row after row from a seeded
generator (Encoder._vilt), so a row's draw depends on its place in a call of several."""
SO400M_HUB_ID = "google/siglip-so400m-patch14-384"
ALLOW_DOWNLOAD_ENV = "VLNAV_ALLOW_DOWNLOAD"
"""Set to 1 to let a hub id that is not cached be downloaded (off by default: nothing waits on the network)."""


class ModelUnavailableError(UserError):
    """The weights of a model cannot be found locally (or its device is missing); the message says how to
    provide them. The user's to fix: `vlnav encoder` prints it as one line and exits 2."""


@dataclass(frozen=True)
class ModelSource:
    """Where a model's weights come from, decided before anything is loaded."""

    model: str
    """What the user asked for (tiny name, so400m-random, directory or hub id)."""
    path: str | None
    """Local directory or cached hub id handed to from_pretrained; None for so400m-random."""
    family: str
    is_tiny: bool
    description: str = ""
    """How reports name the model when its id alone would mislead (a kept model: what it was trained on, its
    size); empty: the id says it."""


# --- resolving a model name --------------------------------------------------------------------------------


def resolve(model: str) -> ModelSource:
    """Decide where ``model`` comes from and which family it is, without touching the network.

    Raises ModelUnavailableError (unknown tiny name, missing directory, hub id not cached) and UserError
    (a checkpoint of a family this project does not support).
    """
    if tiny.is_tiny_name(model):
        if model not in tiny.TINY_SPECS:
            raise ModelUnavailableError(
                f"unknown tiny model {model!r}; built-in tiny models: {', '.join(tiny.TINY_NAMES)}"
            )
        path = tiny.ensure_tiny(model)
        return ModelSource(model, str(path), tiny.TINY_SPECS[model].family, True)
    if model in kept.KEPT_MODELS:
        try:
            path = kept.kept_dir(model)
        except ValueError as exc:
            raise ModelUnavailableError(str(exc)) from None
        return ModelSource(model, str(path), kept.KEPT_MODELS[model].family, False, kept.label(model))
    if so400m_layers(model):
        return ModelSource(model, None, "siglip", False)
    local = Path(model).expanduser()
    if local.is_dir():
        return ModelSource(model, str(local), _family_of(local / "config.json", model), False)
    if model.startswith((".", "/", "~")) or os.sep in model.strip("/").replace("/", "", 1):
        raise ModelUnavailableError(f"model directory {model!r} does not exist")
    config = _cached_hub_file(model, "config.json")
    if config is None:
        if os.environ.get(ALLOW_DOWNLOAD_ENV) == "1":
            return _download(model)
        raise ModelUnavailableError(_how_to_provide(model))
    return ModelSource(model, model, _family_of(Path(config), model), False)


def _cached_hub_file(repo_id: str, filename: str) -> str | None:
    """Path of ``filename`` of hub repo ``repo_id`` in the local Hugging Face cache, or None."""
    from huggingface_hub import try_to_load_from_cache

    try:
        found = try_to_load_from_cache(repo_id, filename)
    except ValueError:  # not a valid repo id
        raise ModelUnavailableError(
            f"{repo_id!r} is neither a tiny model ({', '.join(tiny.TINY_NAMES)}), {SO400M_RANDOM!r}, "
            "an existing directory, nor a hub id like google/siglip-so400m-patch14-384"
        ) from None
    return found if isinstance(found, str) else None


def _download(model: str) -> ModelSource:
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError

    log.info("%s=1: downloading %s", ALLOW_DOWNLOAD_ENV, model)
    try:
        path = snapshot_download(model)
    except (HfHubHTTPError, OSError) as exc:
        raise ModelUnavailableError(f"download of {model!r} failed: {exc}; {_how_to_provide(model)}") from None
    return ModelSource(model, path, _family_of(Path(path) / "config.json", model), False)


def _how_to_provide(model: str) -> str:
    # One line: the CLI prints the first line of an error only.
    return (
        f"model {model!r} is not available locally and vlnav does not wait on the network; provide it by one of: "
        f"`huggingface-cli download {model}` on a machine with internet (fills ~/.cache/huggingface, or $HF_HOME; "
        "copy that cache here); a checkpoint directory (save_pretrained of model + processor) as --model DIR; "
        f"{ALLOW_DOWNLOAD_ENV}=1 to download from this machine; or an offline model: "
        f"{', '.join(kept.KEPT_NAMES)} (pretrained by vlnav on its arena), {', '.join(tiny.TINY_NAMES)} (tiny, "
        f"random weights) or {SO400M_RANDOM} (full-size SigLIP, random weights, for speed only)"
    )


def _family_of(config_json: Path, model: str) -> str:
    try:
        model_type = json.loads(config_json.read_text()).get("model_type")
    except (OSError, ValueError) as exc:
        raise ModelUnavailableError(f"model {model!r}: cannot read {config_json}: {exc}") from None
    if model_type not in FAMILIES:
        raise UserError(f"model {model!r} is a {model_type!r} checkpoint; supported families: {' | '.join(FAMILIES)}")
    return model_type


# --- the full-size random SigLIP ---------------------------------------------------------------------------


def so400m_layers(model: str) -> int:
    """Layers per tower of a random So400M name: 27 for ``so400m-random``, n for ``so400m-random-L<n>`` (1 <= n
    <= 27); 0 for any other name. A malformed ``so400m-random-...`` name is a ModelUnavailableError."""
    if model == SO400M_RANDOM:
        return SO400M_LAYERS
    if not model.startswith(SO400M_RANDOM + "-"):
        return 0
    match = re.fullmatch(re.escape(SO400M_RANDOM) + r"-L([0-9]{1,2})", model)
    if match is None or not 1 <= int(match.group(1)) <= SO400M_LAYERS:
        raise ModelUnavailableError(
            f"unknown model {model!r}: {SO400M_RANDOM} (27 layers) or {SO400M_RANDOM}-L<n> (its first n layers, "
            f"1 <= n <= {SO400M_LAYERS})"
        )
    return int(match.group(1))


def is_full_size(model: str) -> bool:
    """An So400M-size model: a random So400M (any depth: its calls are as wide) or Google's checkpoint."""
    return model == SO400M_HUB_ID or so400m_layers(model) > 0


def deterministic_rows(model: str, max_batch: int, device: str = "cpu") -> int:
    """Rows of every model call of ``model`` on ``device`` (resolved: cpu, cuda, cuda:N) in the deterministic
    mode: ``max_batch``; :data:`FULL_SIZE_CALL_ROWS` for an So400M-size model on a CPU (on a GPU a padded
    row costs little); :data:`VILT_CALL_ROWS` for ViLT. Every caller that must give the live encoder's bits
    (the service, `vlnav reencode`) takes its rows from here; the encoder may still fall back to one row per
    call where its load-time probe fails (Encoder.fallback)."""
    on_cpu = not device.startswith("cuda")
    if on_cpu and is_full_size(model):
        return min(max_batch, FULL_SIZE_CALL_ROWS)
    try:
        family = resolve(model).family
    except UserError:  # not available here: its load says why
        family = None
    return min(max_batch, VILT_CALL_ROWS) if family == "vilt" else max_batch


def batching_text(call_rows: int, fallback: str | None = None) -> str:
    """How an encoder with ``call_rows`` (0: dynamic) calls its model, as reports state it; ``fallback``: why
    it runs one row per call instead of the rows asked for."""
    if not call_rows:
        return "dynamic (arrival order)"
    rows = f"exactly {call_rows} row{'s' * (call_rows != 1)}"
    if fallback:
        return f"deterministic, fallback: every model call of {rows} ({fallback})"
    return f"deterministic: every model call of {rows}{' (padded)' * (call_rows > 1)}"


def so400m_config(num_layers: int = SO400M_LAYERS) -> Any:
    """SiglipConfig of google/siglip-so400m-patch14-384 (``num_layers`` lower only for quick checks)."""
    from transformers import SiglipConfig

    tower = {"hidden_size": 1152, "num_hidden_layers": num_layers, "num_attention_heads": 16, "intermediate_size": 4304}
    # pad = eos = 1 as in the real SigLIP sentencepiece vocabulary (and in tiny.build_tokenizer's).
    text = {
        **tower,
        "vocab_size": 32000,
        "max_position_embeddings": 64,
        "pad_token_id": 1,
        "eos_token_id": 1,
        "bos_token_id": None,
        "projection_size": 1152,
    }
    vision = {**tower, "image_size": 384, "patch_size": 14}
    return SiglipConfig(text_config=text, vision_config=vision)


def build_random_siglip(config: Any, device: str, dtype: torch.dtype) -> tuple[Any, Any]:
    """SiglipModel with seeded random weights built directly on ``device`` (no host copy), cast to ``dtype``,
    and a processor (the project's tokenizer, SigLIP's image processor at the config's image size)."""
    import torch
    from transformers import SiglipModel

    image_px = config.vision_config.image_size
    processor = tiny.build_processor("siglip", image_px, config.text_config.max_position_embeddings)
    # Initialise in float32 (the init functions are written for it), then cast: 3.5 GB at most on the GPU.
    with torch.random.fork_rng(devices=[]), torch.device(device):
        torch.manual_seed(tiny.TINY_SEED)
        model = SiglipModel(config)
    return model.to(dtype).eval(), processor


# --- loading -----------------------------------------------------------------------------------------------


def resolve_device(device: str) -> str:
    """``auto`` -> cuda when a GPU is visible, else cpu; ``cpu``/``cuda``/``cuda:N`` are checked."""
    import torch

    check_device(device)
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ModelUnavailableError(
            f"device {device!r} asked for but torch sees no CUDA GPU "
            f"(torch {torch.__version__}); use --device cpu or auto"
        )
    return device


def resolve_dtype(dtype: str | None, device: str) -> torch.dtype:
    """None -> float32 on CPU, float16 on GPU; else float32 | float16 | bfloat16 (fp32/fp16/bf16)."""
    import torch

    names = {
        "float32": torch.float32,
        "fp32": torch.float32,
        "float16": torch.float16,
        "fp16": torch.float16,
        "half": torch.float16,
        "bfloat16": torch.bfloat16,
        "bf16": torch.bfloat16,
    }
    if dtype is None:
        return torch.float32 if device == "cpu" else torch.float16
    if isinstance(dtype, torch.dtype):
        return dtype
    if dtype not in names:
        raise UserError(f"dtype must be one of {' | '.join(sorted(names))}, got {dtype!r}")
    return names[dtype]


def _from_pretrained(source: ModelSource, device: str, dtype: torch.dtype) -> tuple[Any, Any]:
    # Explicit imports: a star import from transformers would shadow names of this module.
    from transformers import AutoProcessor, CLIPModel, SiglipModel, ViltModel

    model_class: type[PreTrainedModel] = {"siglip": SiglipModel, "clip": CLIPModel, "vilt": ViltModel}[source.family]
    try:
        net = model_class.from_pretrained(source.path, local_files_only=True, dtype=dtype)
        processor = AutoProcessor.from_pretrained(source.path, local_files_only=True)
    except OSError as exc:
        how = (
            "a model directory must hold what save_pretrained writes for the model and its processor "
            "(config.json, model.safetensors, the tokenizer and preprocessor files)"
            if Path(str(source.path)).is_dir()
            else _how_to_provide(source.model)
        )
        raise ModelUnavailableError(f"cannot load {source.model!r} from {source.path}: {exc}; {how}") from None
    return net.to(device).eval(), processor
