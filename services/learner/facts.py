"""What a checkpoint knows about itself: the encoder, embedding kind, task profile, prompt style and instruction
rule it was trained on, read from the training data and read back by whoever acts with it.

* :func:`task_facts`: profile, prompt style and instruction rule as the data shows them (MCAP observation
  batches, or the keys an exported ``.npz`` carries), not as an option's default says.
* :func:`checkpoint_facts`: those facts (and the encoder, kind) from a checkpoint's ``config.json`` alone, with
  no torch import, so a command can check its options before anything starts.
* :func:`settled`: an option given explicitly must agree with the recorded fact (a one-line UserError naming
  both values); an option left unset takes it.

Nothing here imports torch: `vlnav evaluate` checks its options with it before it starts a service.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlnav.common.errors import UserError
from vlnav.common.vocab import respelled

log = logging.getLogger(__name__)

INSTRUCTION_UPDATE_WORDS = ("episode", "step")

CHECKPOINT_FACTS = ("model", "embedding_kind", "profile", "prompt_style")
"""The checkpoint config fields (spelled as the options) an evaluation of a student takes from its checkpoint."""

OLD_CHECKPOINT_KEYS = {"encoder_model_id": "model", "task_profile": "profile"}
"""Old checkpoint config key -> the one written now (common/vocab.py: one spelling per concept)."""

FACT_LABELS = {
    "model": "encoder",
    "embedding_kind": "embedding kind",
    "profile": "task profile",
    "prompt_style": "prompt style",
    "instruction_update": "instruction update",
}


@dataclass(frozen=True)
class TaskFacts:
    """The task side of training data; None where the data cannot tell."""

    profile: str | None = None
    prompt_style: str | None = None
    instruction_update: str | int | None = None
    evidence: str = ""
    """What the facts were read from (e.g. '431 observation batches')."""


def upgrade_checkpoint_config(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` (a checkpoint's config.json) with its old keys (``OLD_CHECKPOINT_KEYS``: written before
    vlnav spelt each concept once) renamed to the ones written now; the one place that reads them."""
    return respelled(config, OLD_CHECKPOINT_KEYS)


def check_instruction_update(value: object, source: str) -> str | int:
    """``value`` if it is a valid instruction rule ('episode', 'step' or an int K >= 1), else a UserError."""
    if value in INSTRUCTION_UPDATE_WORDS or (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
        return value
    raise UserError(f"{source}: instruction_update must be 'episode', 'step' or an int >= 1, got {value!r}")


# --- from the data ---------------------------------------------------------------------------------------------


def task_facts(files: Iterable[Path]) -> TaskFacts:
    """Profile, prompt style and instruction rule of recordings and ``.npz`` files (a UserError when they
    disagree with each other); a fact no file shows is None."""
    files = [Path(f) for f in files]
    parts: list[TaskFacts] = [_npz_facts(f) for f in files if f.suffix == ".npz"]
    mcaps = [f for f in files if f.suffix == ".mcap"]
    if mcaps:
        parts.append(_mcap_facts(mcaps))
    merged: dict[str, Any] = {}
    for name in ("profile", "prompt_style", "instruction_update"):
        values = {getattr(p, name) for p in parts if getattr(p, name) is not None}
        if len(values) > 1:
            raise UserError(f"the data files disagree on the {FACT_LABELS[name]}: {sorted(map(str, values))}")
        merged[name] = values.pop() if values else None
    return TaskFacts(**merged, evidence="; ".join(p.evidence for p in parts if p.evidence))


def _npz_facts(path: Path) -> TaskFacts:
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as z:
            got = {k: str(z[k]) for k in ("profile", "prompt_style", "instruction_update") if k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise UserError(f"{path}: not a readable .npz: {exc}") from None
    stored = got.get("instruction_update")
    update: str | int | None = int(stored) if stored is not None and stored.isdigit() else stored
    if update is not None:
        update = check_instruction_update(update, str(path))
    return TaskFacts(got.get("profile"), got.get("prompt_style"), update, f"{path.name}: stored facts" if got else "")


def _mcap_facts(paths: list[Path]) -> TaskFacts:
    from vlnav.common import dataset

    rows: list[tuple[str, int, int, str]] = []
    profiles: set[str] = set()
    batches = 0
    for m in dataset.iter_observations(paths):
        batches += 1
        profiles.add(m.profile)
        rows += [
            (m.run, int(ep), int(st), text)
            for ep, st, text in zip(m.episodes, m.episode_steps, m.instructions, strict=True)
        ]
    if not batches:
        return TaskFacts()
    if len(profiles) > 1:
        raise UserError(f"the recordings mix task profiles: {sorted(profiles)}")
    return facts_of_rows(
        profiles.pop(), rows, evidence=f"{batches} observation batches", recorded=_recorded_rules(paths)
    )


def _recorded_rules(paths: list[Path]) -> dict[str, set[str | int]]:
    """Run -> the instruction rules its episode events state (recordings made before events carried one: none)."""
    from vlnav.common import dataset, messages
    from vlnav.common.messages import EpisodeEvent, MessageError

    rules: dict[str, set[str | int]] = {}
    for rec in dataset.iter_bus(paths, ("episode",)):
        try:
            m = messages.decode(rec.payload, expect=EpisodeEvent)
        except MessageError:
            continue  # the join counts what it cannot read; a fact needs only the readable events
        if isinstance(m, EpisodeEvent) and m.instruction_update is not None:
            update = m.instruction_update
            rules.setdefault(m.run, set()).add(int(update) if update.isdigit() else update)
    return rules


def facts_of_rows(
    profile: str,
    rows: Iterable[tuple[str, int, int, str]],
    evidence: str = "",
    recorded: dict[str, set[str | int]] | None = None,
) -> TaskFacts:
    """Facts of observation rows (run, episode, episode step, instruction) of one task profile.

    The prompt style is the template the instructions match. The instruction rule of a run is the one its
    episode events state (``recorded``, run -> rules); for a run whose events state none (older recordings) it
    is the profile's unless the data contradicts it (a direction word that changes within an episode under
    'episode', or off the K-step grid), and then the coarsest rule the changes fit.
    """
    from vlnav.common import task as task_mod

    try:
        task = task_mod.get_profile(profile)
    except ValueError as exc:
        raise UserError(f"the recordings' task profile: {exc}") from None
    templates = {
        style: set(task_mod.all_instructions(task.with_overrides(prompt_style=style)))
        for style in ("spatial", "color-only")
    }
    per_episode: dict[tuple[str, int], dict[int, str]] = {}
    styles: set[str] = set()
    unknown: set[str] = set()
    for run, episode, step, text in rows:
        per_episode.setdefault((run, episode), {})[step] = text
        style = next((s for s, known in templates.items() if text in known), None)
        if style is None:
            unknown.add(text)
        else:
            styles.add(style)
    if len(styles) > 1:
        raise UserError(f"the recordings mix prompt styles: {sorted(styles)}")
    prompt_style = styles.pop() if styles and not unknown else None
    if unknown:
        log.warning("instructions match no prompt template (e.g. %r): the prompt style is unknown", min(unknown))
    rules: dict[str, str | int] = {}
    for run in sorted({run for run, _ in per_episode}):
        changes = {
            step
            for (r, _), steps in per_episode.items()
            if r == run
            for step, text in steps.items()
            if step > 0 and step - 1 in steps and steps[step - 1] != text
        }
        stated = (recorded or {}).get(run, set())
        if len(stated) > 1:
            raise UserError(
                f"run {run!r} of the recordings states several instruction rules: {sorted(map(str, stated))}"
            )
        rules[run] = next(iter(stated)) if stated else _rule_for(task.instruction_update, changes)
    if len(set(rules.values())) > 1:
        raise UserError(f"the recordings' runs differ in their instruction update: {rules}")
    return TaskFacts(profile, prompt_style, next(iter(rules.values()), None), evidence)


def _rule_for(profile_rule: str | int, changes: set[int]) -> str | int:
    """The profile's rule when the steps at which the instruction changed fit it; otherwise the coarsest rule
    that fits them (every K steps for the greatest common K > 1, else every step)."""
    if profile_rule == "step" or not changes:
        return profile_rule
    if isinstance(profile_rule, int) and all(s % profile_rule == 0 for s in changes):
        return profile_rule
    k = math.gcd(*changes)
    return k if k > 1 else "step"


# --- from a checkpoint -----------------------------------------------------------------------------------------


def checkpoint_facts(path: Path) -> dict[str, Any] | None:
    """The recorded facts of the checkpoint directory ``path`` (option names as keys: model, embedding_kind,
    profile, prompt_style, instruction_update (None when not recorded)); None when ``path`` holds no
    config.json (load_checkpoint names what is missing). A config.json that is not JSON is a UserError."""
    config_path = Path(path) / "config.json"
    if not config_path.is_file():
        return None
    try:
        config = json.loads(config_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{config_path} is not valid JSON: {exc}") from None
    if not isinstance(config, dict):
        raise UserError(f"{config_path}: not a checkpoint config (a JSON object)")
    config = upgrade_checkpoint_config(config)
    facts = {name: config.get(name) for name in CHECKPOINT_FACTS}
    facts["instruction_update"] = config.get("instruction_update")
    return facts


def settled(flag: str, given: Any, name: str, recorded: Any, where: str, default: Any = None, hint: bool = True) -> Any:
    """The value to use for one fact: the recorded one, which an explicit ``given`` must equal (a one-line
    UserError naming both values otherwise); ``default`` when neither says."""
    if given is not None and recorded is not None and given != recorded:
        fix = f"; drop {flag} or pass {flag} {recorded}" if hint else ""
        raise UserError(f"{flag} {given} disagrees with {where}: {FACT_LABELS.get(name, name)} {recorded!r}{fix}")
    if given is not None:
        return given
    return recorded if recorded is not None else default


def student_settings(values: dict[str, Any], checkpoint: Path | None, flags: dict[str, str]) -> dict[str, Any]:
    """``values`` (option name -> value or None) of an evaluation of the student ``checkpoint``, each unset one
    taken from what the checkpoint records, each set one checked against it; None where neither says."""
    facts = checkpoint_facts(checkpoint) if checkpoint is not None else None
    if facts is None:
        return dict(values)
    where = f"the checkpoint {checkpoint}"
    out = {name: settled(flags[name], v, name, facts.get(name), where) for name, v in values.items()}
    update = facts.get("instruction_update")
    profile = out.get("profile")
    if update is not None and profile is not None:
        from vlnav.common import task as task_mod

        try:
            rule = task_mod.get_profile(profile).instruction_update
        except ValueError as exc:
            raise UserError(str(exc)) from None
        if rule != update:
            raise UserError(
                f"{where} was trained with instruction_update {update!r}, but profile {profile!r} updates "
                f"the instruction per {rule!r}: evaluate it on a profile with the same rule"
            )
    return out
