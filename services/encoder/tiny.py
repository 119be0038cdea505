"""Builds the tiny, seeded, offline stand-ins of SigLIP, CLIP and ViLT and caches them as checkpoints.

A tiny model is the real transformers architecture (``SiglipModel``, ``CLIPModel``, ``ViltModel``) at a
small size with random weights drawn under a fixed seed, a word-level tokenizer built here over the words of
the instruction templates, and the family's own image processor sized to the tiny input. It is written with
``save_pretrained`` to ``$VLNAV_MODEL_CACHE/<name>`` (default ``~/.cache/vlnav/models/<name>``) and read back
by the encoder through the same ``from_pretrained(<dir>)`` path as a real checkpoint, so tests and the offline
default exercise the real loading code.

Building is idempotent and safe when several processes build at once: each builds into its own temporary
directory beside the target and renames it into place; whoever loses the rename discards its copy and uses
the winner's. A marker file records the recipe version so that a cache written by an older recipe is rebuilt.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import threading
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from transformers import PretrainedConfig, PreTrainedTokenizerFast, ProcessorMixin

log = logging.getLogger(__name__)

MODEL_CACHE_ENV = "VLNAV_MODEL_CACHE"
"""Environment variable that overrides the directory holding the tiny checkpoints."""

TINY_SEED = 0
"""torch seed the tiny weights are drawn under: same seed, bit-identical weights."""

RECIPE_VERSION = 1
"""Bump when anything below changes what a tiny checkpoint contains, so stale caches are rebuilt."""

MARKER_FILE = "vlnav_tiny.json"

# Words of the instruction templates (paper and authors' code, spatial and colour-only prompts) plus a few
# near synonyms, so that every instruction the task can produce maps to known tokens and not to <unk>.
VOCAB_WORDS: tuple[str, ...] = (
    "the",
    "a",
    "an",
    "target",
    "is",
    "ball",
    "sphere",
    "which",
    "to",
    "your",
    "you",
    "left",
    "right",
    "straight",
    "ahead",
    "in",
    "front",
    "of",
    "behind",
    "move",
    "toward",
    "towards",
    "go",
    "drive",
    "turn",
    "find",
    "reach",
    "and",
    "at",
    "on",
    "red",
    "green",
    "blue",
    "yellow",
    "pink",
    "orange",
    "purple",
    "white",
    "black",
    "colour",
    "color",
    ".",
    ",",
    "!",
    "?",
    "'",
    "-",
)


@dataclass(frozen=True)
class TinySpec:
    """Size of one tiny model."""

    family: str
    """Model family: "siglip", "clip" or "vilt"."""
    hidden_size: int
    """Transformer width of both towers (ViLT: of its single stream)."""
    num_layers: int
    """Transformer layers per tower."""
    num_heads: int
    """Attention heads; must divide hidden_size."""
    intermediate_size: int
    """Width of the MLP inside each layer."""
    image_size_px: int
    """Side of the square image the model sees after the processor's resize."""
    patch_size_px: int
    """Side of one image patch; must divide image_size_px."""
    text_max_tokens: int
    """Text length the tokenizer pads to (the family's real max length)."""
    projection_dim: int | None = None
    """CLIP only: size of the shared embedding the towers project into."""

    def __post_init__(self) -> None:
        if self.family not in ("siglip", "clip", "vilt"):
            raise ValueError(f"TinySpec.family must be siglip, clip or vilt, got {self.family!r}")
        if self.hidden_size % self.num_heads:
            raise ValueError(f"TinySpec.num_heads={self.num_heads} does not divide hidden_size={self.hidden_size}")
        if self.image_size_px % self.patch_size_px:
            raise ValueError(
                f"TinySpec.patch_size_px={self.patch_size_px} does not divide image_size_px={self.image_size_px}"
            )


# Embedding sizes differ on purpose (64, 32, 48): a wiring mistake that reads the wrong width shows up.
TINY_SPECS: dict[str, TinySpec] = {
    "tiny-siglip": TinySpec("siglip", 64, 2, 2, 128, 64, 8, text_max_tokens=64),
    "tiny-clip": TinySpec("clip", 64, 2, 2, 128, 64, 8, text_max_tokens=77, projection_dim=32),
    "tiny-vilt": TinySpec("vilt", 48, 2, 2, 96, 64, 8, text_max_tokens=40),
}
TINY_NAMES: tuple[str, ...] = tuple(TINY_SPECS)

# One build at a time inside a process: the seeded draw uses torch's global generator.
_BUILD_LOCK = threading.Lock()


def is_tiny_name(name: str) -> bool:
    """True when ``name`` asks for a tiny model (``tiny-...``), known or not."""
    return name.startswith("tiny-")


def model_cache_dir() -> Path:
    """Directory holding the tiny checkpoints: ``$VLNAV_MODEL_CACHE`` or ``~/.cache/vlnav/models``."""
    override = os.environ.get(MODEL_CACHE_ENV)
    if override:
        return Path(override).expanduser()
    return Path.home() / ".cache" / "vlnav" / "models"


def ensure_tiny(name: str, cache_dir: Path | str | None = None) -> Path:
    """Return the directory of tiny model ``name``, building it first if it is missing or stale.

    Raises ValueError for a name that is not one of ``TINY_NAMES``.
    """
    spec = _spec(name)
    root = Path(cache_dir).expanduser() if cache_dir is not None else model_cache_dir()
    target = root / name
    if _is_current(target, name):
        return target
    root.mkdir(parents=True, exist_ok=True)
    with _BUILD_LOCK:
        if _is_current(target, name):
            return target
        tmp = Path(tempfile.mkdtemp(prefix=f".{name}.build-", dir=root))
        try:
            write_tiny(spec, name, tmp)
            _share(tmp)
            _install(tmp, target, name)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return target


def write_tiny(spec: TinySpec, name: str, out_dir: Path) -> None:
    """Build tiny model ``name`` from ``spec`` and ``save_pretrained`` model and processor into ``out_dir``."""
    import torch

    config = build_config(spec)
    model_class = _model_class(spec.family)
    # fork_rng keeps the caller's random stream untouched; the seed makes the draw reproducible.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(TINY_SEED)
        model = model_class(config)
    model.eval()
    processor = build_processor(spec.family, spec.image_size_px, spec.text_max_tokens)
    model.save_pretrained(out_dir)
    processor.save_pretrained(out_dir)
    marker = {"name": name, "recipe_version": RECIPE_VERSION, "seed": TINY_SEED, "family": spec.family}
    (out_dir / MARKER_FILE).write_text(json.dumps(marker, indent=2, sort_keys=True) + "\n")
    log.info("built tiny model %s (%s, width %d) in %s", name, spec.family, spec.hidden_size, out_dir)


def build_config(spec: TinySpec) -> PretrainedConfig:
    """The transformers config of a tiny model (special token ids match ``build_tokenizer``)."""
    from transformers import CLIPConfig, SiglipConfig, ViltConfig

    ids = _special_token_ids(spec.family)
    vocab_size = len(_vocabulary(spec.family))
    tower = {
        "hidden_size": spec.hidden_size,
        "intermediate_size": spec.intermediate_size,
        "num_hidden_layers": spec.num_layers,
        "num_attention_heads": spec.num_heads,
    }
    vision = {**tower, "image_size": spec.image_size_px, "patch_size": spec.patch_size_px}
    text: dict[str, int | None] = {**tower, "vocab_size": vocab_size, "max_position_embeddings": spec.text_max_tokens}
    if spec.family == "siglip":
        text.update(pad_token_id=ids["pad"], eos_token_id=ids["eos"], bos_token_id=None)
        return SiglipConfig(text_config=text, vision_config=vision)
    if spec.family == "clip":
        text.update(pad_token_id=ids["pad"], eos_token_id=ids["eos"], bos_token_id=ids["bos"])
        return CLIPConfig(text_config=text, vision_config=vision, projection_dim=spec.projection_dim)
    return ViltConfig(
        vocab_size=vocab_size,
        hidden_size=spec.hidden_size,
        intermediate_size=spec.intermediate_size,
        num_hidden_layers=spec.num_layers,
        num_attention_heads=spec.num_heads,
        image_size=spec.image_size_px,
        patch_size=spec.patch_size_px,
        max_position_embeddings=spec.text_max_tokens,
        pad_token_id=ids["pad"],
    )


def build_tokenizer(
    family: str, max_tokens: int, words: tuple[str, ...] = VOCAB_WORDS, padding_side: str = "right"
) -> PreTrainedTokenizerFast:
    """Word-level tokenizer over ``words`` (default ``VOCAB_WORDS``) with the special tokens the family's model
    expects.

    Lower-cases, splits on whitespace and punctuation, and appends or wraps the family's special tokens:
    SigLIP ``... </s>`` (pad = ``</s>`` as in the real SigLIP tokenizer), CLIP
    ``<|startoftext|> ... <|endoftext|>`` (pad = end of text), ViLT ``[CLS] ... [SEP]`` (pad = ``[PAD]``).
    """
    from tokenizers import Tokenizer, normalizers, pre_tokenizers, processors
    from tokenizers.models import WordLevel
    from transformers import PreTrainedTokenizerFast

    vocab = _vocabulary(family, words)
    names = _special_token_names(family)
    core = Tokenizer(WordLevel(vocab=vocab, unk_token=names["unk"]))
    core.normalizer = normalizers.Lowercase()
    # Whitespace splits "ball." into "ball" and "." (regex \w+|[^\w\s]+).
    core.pre_tokenizer = pre_tokenizers.Whitespace()
    if family == "siglip":
        template, specials = "$A </s>", ["</s>"]
    elif family == "clip":
        template, specials = "<|startoftext|> $A <|endoftext|>", ["<|startoftext|>", "<|endoftext|>"]
    else:
        template, specials = "[CLS] $A [SEP]", ["[CLS]", "[SEP]"]
    core.post_processor = processors.TemplateProcessing(
        single=template, special_tokens=[(tok, vocab[tok]) for tok in specials]
    )
    kwargs: dict[str, Any] = {
        "tokenizer_object": core,
        "unk_token": names["unk"],
        "pad_token": names["pad"],
        "model_max_length": max_tokens,
        "padding_side": padding_side,
    }
    if family == "siglip":
        kwargs["eos_token"] = names["eos"]
    elif family == "clip":
        kwargs.update(bos_token=names["bos"], eos_token=names["eos"])
    else:
        kwargs.update(cls_token="[CLS]", sep_token="[SEP]")
    return PreTrainedTokenizerFast(**kwargs)


def build_image_processor(family: str, image_size_px: int) -> Any:
    """The family's own image processor, resizing to ``image_size_px`` the way the real checkpoint does.

    SigLIP: resize to a square, mean/std 0.5. CLIP: shortest edge, then centre crop, CLIP's mean/std.
    ViLT: shortest edge, sides rounded down to a multiple of 32, plus a pixel mask.
    """
    from transformers import CLIPImageProcessor, SiglipImageProcessor, ViltImageProcessor

    if family == "siglip":
        return SiglipImageProcessor(size={"height": image_size_px, "width": image_size_px})
    if family == "clip":
        return CLIPImageProcessor(
            size={"shortest_edge": image_size_px},
            crop_size={"height": image_size_px, "width": image_size_px},
        )
    # transformers types __init__ with the base ImagesKwargs; size_divisor is in ViltImageProcessorKwargs, the
    # kwargs this class accepts (its valid_kwargs).
    return ViltImageProcessor(size={"shortest_edge": image_size_px}, size_divisor=32)  # type: ignore[call-arg]


def build_processor(
    family: str, image_size_px: int, max_tokens: int, words: tuple[str, ...] = VOCAB_WORDS, padding_side: str = "right"
) -> ProcessorMixin:
    """Family processor (``SiglipProcessor`` / ``CLIPProcessor`` / ``ViltProcessor``) from the parts above."""
    from transformers import CLIPProcessor, SiglipProcessor, ViltProcessor

    processor_class = {"siglip": SiglipProcessor, "clip": CLIPProcessor, "vilt": ViltProcessor}[family]
    return processor_class(
        image_processor=build_image_processor(family, image_size_px),
        tokenizer=build_tokenizer(family, max_tokens, words, padding_side),
    )


# --- helpers -------------------------------------------------------------------------------------------------


def _spec(name: str) -> TinySpec:
    try:
        return TINY_SPECS[name]
    except KeyError:
        raise ValueError(f"unknown tiny model {name!r}; built-in tiny models: {', '.join(TINY_NAMES)}") from None


def _model_class(family: str) -> type:
    from transformers import CLIPModel, SiglipModel, ViltModel

    return {"siglip": SiglipModel, "clip": CLIPModel, "vilt": ViltModel}[family]


def _special_token_names(family: str) -> dict[str, str]:
    if family == "siglip":
        return {"pad": "</s>", "eos": "</s>", "unk": "<unk>"}
    if family == "clip":
        return {"bos": "<|startoftext|>", "eos": "<|endoftext|>", "pad": "<|endoftext|>", "unk": "<|unk|>"}
    return {"pad": "[PAD]", "unk": "[UNK]", "cls": "[CLS]", "sep": "[SEP]"}


def _vocabulary(family: str, words: tuple[str, ...] = VOCAB_WORDS) -> dict[str, int]:
    # Special tokens where the real tokenizers keep them: SigLIP's sentencepiece starts
    # <pad>, </s>, <unk>; BERT (ViLT) starts [PAD] and keeps [UNK]/[CLS]/[SEP] low; CLIP puts them last.
    if family == "siglip":
        leading, trailing = ["<pad>", "</s>", "<unk>"], []
    elif family == "clip":
        leading, trailing = [], ["<|startoftext|>", "<|endoftext|>", "<|unk|>"]
    else:
        leading, trailing = ["[PAD]", "[UNK]", "[CLS]", "[SEP]"], []
    tokens = leading + list(words) + trailing
    return {tok: i for i, tok in enumerate(tokens)}


def vocabulary_size(family: str, words: tuple[str, ...] = VOCAB_WORDS) -> int:
    """Tokens of the word-level tokenizer over ``words`` (special tokens included)."""
    return len(_vocabulary(family, words))


def special_token_ids(family: str) -> dict[str, int]:
    """Ids of the family's special tokens (pad, eos, ...) in the word-level tokenizer (the same whatever the words:
    SigLIP's and ViLT's lead the vocabulary; CLIP's trail it and move with it, so use only VOCAB_WORDS there)."""
    return _special_token_ids(family)


def _special_token_ids(family: str) -> dict[str, int]:
    vocab = _vocabulary(family)
    return {role: vocab[tok] for role, tok in _special_token_names(family).items()}


def _is_current(target: Path, name: str) -> bool:
    marker = target / MARKER_FILE
    try:
        data = json.loads(marker.read_text())
    except (OSError, ValueError):
        return False
    return data.get("name") == name and data.get("recipe_version") == RECIPE_VERSION


def share_permissions(directory: Path) -> None:
    """Give a written checkpoint directory the permissions of an ordinary one (see ``_share``)."""
    _share(directory)


def _share(directory: Path) -> None:
    """Give the build the permissions of an ordinary directory (mkdtemp and safetensors use 0700/0600)."""
    umask = _current_umask()
    os.chmod(directory, 0o777 & ~umask)
    for path in directory.iterdir():
        os.chmod(path, 0o666 & ~umask)


def _current_umask() -> int:
    # Read, not set-and-restore: os.umask would change it for every thread of the process meanwhile.
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


def _install(built: Path, target: Path, name: str) -> None:
    """Move a finished build into place atomically; keep a concurrent winner's copy if there is one."""
    if target.exists() and not _is_current(target, name):
        # Stale or broken (older recipe, interrupted copy by hand): move it aside, then replace.
        aside = target.with_name(f".{name}.stale-{uuid.uuid4().hex}")
        try:
            os.rename(target, aside)
        except FileNotFoundError:
            pass  # another process moved it first
        else:
            shutil.rmtree(aside, ignore_errors=True)
    try:
        os.rename(built, target)
    except OSError:
        # rename onto a non-empty directory fails: another process installed its build first.
        if not _is_current(target, name):
            raise
        log.debug("tiny model %s was installed concurrently; using %s", name, target)
