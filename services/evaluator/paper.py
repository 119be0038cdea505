"""The paper's published figures as data, each with where it comes from, for reports to set beside ours.

The paper is the LaTeX source in ``shared/seed/000_e0742c32143fa7a3.txt`` ("Can Pretrained
Vision-Language Embeddings Alone Guide Robot Navigation?"). Section names below are the paper's own.
Facts from the authors' code (not printed in the paper) come from ``shared/notes/reference-code.md``
and are marked so.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, overload

#: The authors' BC evaluation loop incremented its step counter three times per policy step
#: (reference-code.md, "Results and the step-count artifact"); expert counts were not affected.
TRIPLE_COUNT_FACTOR = 3

PAPER_CITATION = (
    "Can Pretrained Vision-Language Embeddings Alone Guide Robot Navigation? (code: github.com/oadamharoon/text2nav)"
)


@dataclass(frozen=True)
class PaperPolicyResult:
    """One policy's evaluation as the paper reports it."""

    key: str
    """Stable identifier: "expert", "bc_siglip", "bc_clip", "bc_vilt"."""
    label: str
    """Human-readable name for tables."""
    family: str | None
    """Encoder family the BC policy used ("siglip", "clip", "vilt"); None for the expert."""
    n_episodes: int
    """Evaluation episodes the paper states."""
    success_pct: float
    """Success rate in percent, as printed."""
    ci95_pct: tuple[float, float] | None
    """95 % interval in percent as printed (a normal-approximation interval), None where not given."""
    steps_mean: float | None
    """Mean steps of successful episodes as printed (triple-counted for BC, see steps_triple_counted)."""
    steps_min: float | None
    """Fewest steps of a successful episode as printed."""
    steps_max: float | None
    """Most steps of a successful episode as printed."""
    steps_triple_counted: bool
    """True where the printed steps carry the authors' counting bug and are 3x the real policy steps."""
    source: str
    """Where in the paper (section / table / figure) these numbers are printed."""

    @property
    def successes(self) -> int:
        """Successful episodes implied by success_pct and n_episodes."""
        return round(self.success_pct * self.n_episodes / 100.0)

    # A count in is a count out, so a caller that checked for None keeps a float.
    @overload
    def real_steps(self, value: float) -> float: ...
    @overload
    def real_steps(self, value: float | None) -> float | None: ...
    def real_steps(self, value: float | None) -> float | None:
        """A printed step count converted to real policy steps (divided by 3 where triple-counted)."""
        if value is None:
            return None
        return value / TRIPLE_COUNT_FACTOR if self.steps_triple_counted else value

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["ci95_pct"] = list(self.ci95_pct) if self.ci95_pct else None
        d["successes"] = self.successes
        d["steps_real"] = {
            "mean": self.real_steps(self.steps_mean),
            "min": self.real_steps(self.steps_min),
            "max": self.real_steps(self.steps_max),
        }
        return d


_RESULTS_TABLE = "Sec. Results, Table 'Performance comparison between policies' (tab:results)"
_MODEL_CMP = "Sec. Baseline Evaluation: Multi-Model Comparison (Fig. model_comparison and text)"
_CI_PARA = "Sec. Baseline Evaluation, paragraph 'Statistical Significance'"


def _compared(
    key: str, label: str, family: str, success_pct: float, ci95_pct: tuple[float, float], steps_mean: float
) -> PaperPolicyResult:
    """A BC policy that only the multi-model comparison reports: 100 episodes each (Sec. Baseline Evaluation:
    "evaluating each on 100 episodes"), a mean step count but no fewest or most, counted three times like
    SigLIP's (reference-code.md)."""
    return PaperPolicyResult(
        key,
        label,
        family,
        n_episodes=100,
        success_pct=success_pct,
        ci95_pct=ci95_pct,
        steps_mean=steps_mean,
        steps_min=None,
        steps_max=None,
        steps_triple_counted=True,
        source=_MODEL_CMP + "; CI: " + _CI_PARA,
    )


# key, label, family; success % and mean steps from _MODEL_CMP, the interval from _CI_PARA (each quoted above its row).
_COMPARED_ROWS = (
    # "CLIP (62.0%)", "CLIP (62.0% [52.5% - 71.5%])", "compared to CLIP's 417.6 ... timesteps"
    ("bc_clip", "BC on CLIP ViT-B/32 joint embedding", "clip", 62.0, (52.5, 71.5), 417.6),
    # "ViLT (40.0%)", "ViLT (40.0% [30.4% - 49.6%])", "and ViLT's 472.0 timesteps"
    ("bc_vilt", "BC on ViLT (VQA) embedding", "vilt", 40.0, (30.4, 49.6), 472.0),
)

POLICY_RESULTS: dict[str, PaperPolicyResult] = {
    "expert": PaperPolicyResult(
        key="expert",
        label="expert (PPO, privileged state)",
        family=None,
        n_episodes=100,  # Sec. Experimental Setup, 'Evaluation Protocol': "100 test episodes"
        success_pct=100.0,  # tab:results, "Success Rate (%)", pi_beta column
        ci95_pct=None,  # not printed
        steps_mean=113.97,  # tab:results, "Avg Timesteps", pi_beta
        steps_min=73.0,  # tab:results, "Min Timesteps", pi_beta
        steps_max=154.0,  # tab:results, "Max Timesteps", pi_beta
        steps_triple_counted=False,  # reference-code.md: expert counts match the code (215/215, 113.97)
        source=_RESULTS_TABLE,
    ),
    "bc_siglip": PaperPolicyResult(
        key="bc_siglip",
        label="BC on SigLIP joint embedding (spatial prompt)",
        family="siglip",
        n_episodes=100,  # Sec. Experimental Setup, 'Evaluation Protocol'; Sec. Baseline Evaluation "100 episodes"
        success_pct=74.0,  # tab:results, "Success Rate (%)", pi column; also abstract and Fig. model_comparison
        ci95_pct=(65.4, 82.6),  # _CI_PARA: "SigLIP (74.0% [65.4% - 82.6%])"
        steps_mean=369.4,  # tab:results, "Avg Timesteps", pi
        steps_min=216.0,  # tab:results, "Min Timesteps", pi
        steps_max=828.0,  # tab:results, "Max Timesteps", pi
        steps_triple_counted=True,  # reference-code.md: every BC count divisible by 3; real ~123 (72-276)
        source=_RESULTS_TABLE + "; CI: " + _CI_PARA,
    ),
    **{row[0]: _compared(*row) for row in _COMPARED_ROWS},
}

#: What the authors' evaluation logs hold, where it differs from or adds to the paper (reference-code.md).
CODE_FACTS: dict[str, str] = {
    "expert": "215/215 successes, mean 113.97 steps (min 73, max 154): matches the paper",
    "bc_siglip": (
        "74 successes in 99 real episodes (100 rows, one a placeholder); successful episodes 369.4 counted "
        "steps = about 123 real policy steps (72-276); all 25 failures left the arena (71-243 steps), none "
        "timed out"
    ),
    "bc_clip": "62/100 successes, mean 417.6 counted steps (about 139 real)",
    "bc_vilt": "40/100 successes, mean 472.0 counted steps (about 157 real)",
}


@dataclass(frozen=True)
class PaperSpatialProbe:
    """One model's row of the paper's spatial-sensitivity table (cosine distances of joint embeddings)."""

    model: str
    """Model name as printed."""
    family: str
    """Encoder family: "siglip", "clip", "vilt"."""
    same_mean: float
    """Mean cosine distance, reference vs image with the object in the same 3x3 grid cell."""
    same_std: float
    """Std of that distance."""
    diff_mean: float
    """Mean cosine distance, reference vs image with the object in a different cell."""
    diff_std: float
    """Std of that distance."""
    relative_difference_pct: float
    """(diff_mean - same_mean) / same_mean in percent, as printed in the text."""
    source: str
    """Where these numbers are printed."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_SPATIAL_TABLE = (
    "Sec. Vision-Language Model Selection, Table 1 'VLM spatial sensitivity analysis' (tab:spatial_vlm_eval)"
)
_SPATIAL_TEXT = "Sec. Vision-Language Model Selection, text after Table 1"

# Table 1 (same-cell mu, sigma; different-cell mu, sigma) and the text's relative difference, row by row.
_SPATIAL_ROWS = (
    ("vilt", "ViLT (VQA)", 0.0380, 0.0374, 0.0442, 0.0447, 16.3),
    ("clip", "CLIP (ViT-B/32)", 0.0276, 0.0130, 0.0312, 0.0144, 13.0),
    ("siglip", "SigLIP (So400M-Patch14-384)", 0.0245, 0.0118, 0.0310, 0.0145, 26.5),
)

SPATIAL_PROBE: dict[str, PaperSpatialProbe] = {
    family: PaperSpatialProbe(
        model,
        family,
        same_m,
        same_s,
        diff_m,
        diff_s,
        rel,
        source=_SPATIAL_TABLE + "; relative difference: " + _SPATIAL_TEXT,
    )
    for family, model, same_m, same_s, diff_m, diff_s, rel in _SPATIAL_ROWS
}

#: BC training loss: the paper's text, and the authors' logged values by epoch (reference-code.md, "BC policy").
BC_LOSS_PAPER_FINAL = 0.06  # Sec. Results, paragraph 'Learning Dynamics': "eventually stabilizing around 0.06"
BC_LOSS_CODE_BY_EPOCH: dict[int, float] = {1: 0.187, 20: 0.092, 50: 0.063, 100: 0.058}  # reference-code.md
BC_LOSS_NOTE = (
    "the authors' epochs are 10,000 gradient steps of batch 100 each (reference-code.md), "
    "so their epoch axis is not ours"
)

#: The learned policy's episode returns (Sec. Results, paragraph 'Reward and Consistency'):
#: "rewards ranging from approximately -8 to -13". The reward scale of that run is not stated.
BC_RETURN_RANGE_PAPER = (-13.0, -8.0)

#: Task as the paper's text defines it (Sec. Experimental Setup, 'Task Definition') and as the code ran it.
TASK_PAPER_TEXT = "success within 0.1 m of the target, at most 1000 timesteps"
TASK_CODE = "success within 0.3 m (3-D, root to sphere centre), 600 policy steps at 30 Hz (reference-code.md)"


def anchor_note(profile: str) -> str:
    """Which of our profiles the paper's student figures are an anchor for. The authors' code, which produced
    them, recomputed the instruction every frame and counted success at 0.3 m (our `reference` profile); the
    paper's text fixes the instruction per episode at 0.1 m (our `paper` profile), which the authors never ran."""
    if profile == "reference":
        return (
            "The paper's student figures (BC on SigLIP 74.0 %) were measured as the authors' code ran: the "
            "instruction recomputed every frame, success at 0.3 m. This run's `reference` profile is that task, "
            "so they are its anchor."
        )
    return (
        f"The paper's student figures (BC on SigLIP 74.0 %) were measured as the authors' code ran (the "
        f"instruction recomputed every frame, success at 0.3 m: our `reference` profile), not on the task of the "
        f"paper's text that profile `{profile}` runs: they are no anchor for this run's students; compare them "
        "with a `--profile reference` run."
    )


#: Colour-only prompts: the paper gives no number, only "significantly lower performance"
#: (Sec. Discussion, prompt design paragraph).
COLOR_ONLY_PAPER = "no number printed: 'yielded significantly lower performance' (Sec. Discussion)"


def encoder_family(model: str | None) -> str | None:
    """Encoder family named by a model id or label ("siglip", "clip", "vilt"), or None if none is named."""
    if not model:
        return None
    s = model.lower()
    for fam in ("siglip", "vilt", "clip"):
        if fam in s:
            return fam
    return None


_CONTROL_MARKERS = (
    "text-only",
    "text only",
    "image-only",
    "image only",
    "color-only",
    "colour-only",
    "color only",
    "colour only",
)


def match_policy(label: str, model: str | None = None) -> str | None:
    """Key of the paper's row that corresponds to one of our policy labels, or None.

    "expert..." matches the expert. A student/BC label matches the BC row of its encoder family (named in
    the label, else taken from model), unless it is a control (text-only, image-only,
    colour-only): the paper printed no number for those.
    """
    s = label.lower().strip()
    if s.startswith("expert"):
        return "expert"
    if any(m in s for m in _CONTROL_MARKERS):
        return None
    if "student" in s or "bc" in s.split() or s.startswith("bc"):
        fam = encoder_family(label) or encoder_family(model)
        if fam is not None:
            return f"bc_{fam}"
    return None


def paper_figures() -> dict[str, Any]:
    """All the paper's figures in JSON-ready form."""
    return {
        "citation": PAPER_CITATION,
        "policies": {k: v.to_dict() for k, v in POLICY_RESULTS.items()},
        "code_facts": dict(CODE_FACTS),
        "spatial_probe": {k: v.to_dict() for k, v in SPATIAL_PROBE.items()},
        "bc_loss": {
            "paper_final": BC_LOSS_PAPER_FINAL,
            "code_by_epoch": {str(k): v for k, v in BC_LOSS_CODE_BY_EPOCH.items()},
            "note": BC_LOSS_NOTE,
        },
        "bc_return_range": list(BC_RETURN_RANGE_PAPER),
        "task_paper_text": TASK_PAPER_TEXT,
        "task_code": TASK_CODE,
        "color_only": COLOR_ONLY_PAPER,
        "triple_count_factor": TRIPLE_COUNT_FACTOR,
    }


#: The models the paper evaluated (Sec. Vision-Language Model Selection; Sec. Baseline Evaluation).
PAPER_MODELS = {
    "siglip": "google/siglip-so400m-patch14-384",
    "clip": "openai/clip-vit-base-patch32",
    "vilt": "dandelin/vilt-b32-finetuned-vqa",
}


def is_paper_model(model: str | None) -> bool:
    """Whether ``model`` is one of the paper's models (a hub id, or a local copy whose directory has the
    hub id's name): only then do the paper's numbers stand beside ours."""
    if not model:
        return False
    name = model.rstrip("/")
    return any(name == hub or name.endswith("/" + hub.split("/")[1]) for hub in PAPER_MODELS.values())


def not_paper_model_note(model: str) -> str:
    """The banner of a report whose encoder is not the paper's."""
    return (
        f"Encoder `{model}` is not one of the paper's models ({', '.join(PAPER_MODELS.values())}): the "
        "results are about this encoder, and the paper's figures are shown apart, not beside ours."
    )
