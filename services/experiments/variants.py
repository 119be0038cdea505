"""What a pipeline trains and evaluates: the paper's setting, its controls, students with memory and the BC
budget of DAgger, each a :class:`Variant` with its report label and folder name."""

from __future__ import annotations

import dataclasses
import re

from vlnav.common.vocab import EmbeddingKind, PromptStyle


@dataclasses.dataclass(frozen=True)
class Variant:
    """One student trained and evaluated: the paper's setting or a control."""

    label: str
    """Policy label in the report."""
    embedding_kind: str
    """Embedding kind (common.vocab.EMBEDDING_KINDS)."""
    prompt_style: str
    """Instruction style of its demonstrations and of its evaluation."""
    short: str
    """Name in progress lines."""
    model: str = ""
    """Encoder model of this student; empty: the pipeline's model."""
    method: str = "bc"
    """bc, or dagger<i>: the student of DAgger iteration i (services/experiments/dagger.py)."""
    context: int = 1
    """Embeddings per input row (a student with memory when > 1: services/learner/context.py)."""

    @property
    def slug(self) -> str:
        """Its folder and stage name: method, memory, model, kind and prompt style (bc-<slug>/seed<k>)."""
        model = re.sub(r"[^A-Za-z0-9_.\-]", "_", self.model) + "-" if self.model else ""
        method = "" if self.method == "bc" else f"{self.method}-"
        memory = f"ctx{self.context}-" if self.context > 1 else ""
        return f"{method}{memory}{model}{self.embedding_kind}-{self.prompt_style}"


PAPER_VARIANT = Variant("student (joint, spatial prompt)", EmbeddingKind.JOINT, PromptStyle.SPATIAL, "joint")
CONTROLS = (
    Variant("control (text-only embedding)", EmbeddingKind.TEXT, PromptStyle.SPATIAL, "text-only"),
    Variant("control (image-only embedding)", EmbeddingKind.IMAGE, PromptStyle.SPATIAL, "image-only"),
    Variant("control (joint, color-only prompt)", EmbeddingKind.JOINT, PromptStyle.COLOR_ONLY, "color-only"),
)


def with_memory(v: Variant, k: int) -> Variant:
    """Setting ``v`` with memory: the last ``k`` embeddings of the episode as its input ("student (joint, ...)"
    becomes "student with memory (joint, ..., last k embeddings)")."""
    first, rest = v.label.split(" ", 1)
    return dataclasses.replace(
        v, label=f"{first} with memory {rest[:-1]}, last {k} embeddings)", short=f"{v.short} memory {k}", context=k
    )


def memory_variant(k: int) -> Variant:
    """The paper's setting with memory."""
    return dataclasses.replace(with_memory(PAPER_VARIANT, k), short=f"memory {k}")


BUDGET_VARIANT = Variant(
    "BC at DAgger's episodes (joint, spatial prompt)",
    EmbeddingKind.JOINT,
    PromptStyle.SPATIAL,
    "BC budget",
    method="budget",
)
"""BC on as many expert episodes as DAgger's demonstrations and iterations together (the same seed, so the
first of them are the demonstrations' episodes): what DAgger's extra labels would give as plain demonstrations."""


def student_label(v: Variant, seed: int) -> str:
    """The report's label of one trained student: its setting and BC seed."""
    return f"{v.label} · seed {seed}"
