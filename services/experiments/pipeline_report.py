"""The report of a `vlnav pipeline` run: its results, the comparisons its claims rest on, its figures, and the
settings it ran with (:func:`pipeline_meta`), written once the stages of services/experiments/pipeline.py are done.
The names of what the stages leave for it (the demonstrations' results key, the evaluations' recordings) are
here too.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vlnav.common.config import to_dict
from vlnav.common.machine import COMPUTED_ON, compute_identity, describe
from vlnav.common.task import get_profile
from vlnav.services.experiments import dagger
from vlnav.services.experiments.config import PipelineConfig
from vlnav.services.experiments.variants import PAPER_VARIANT, Variant, memory_variant, student_label
from vlnav.services.stack.config import DETERMINISTIC_ROWS
from vlnav.services.stack.launcher import child_threads

if TYPE_CHECKING:
    from vlnav.services.experiments.pipeline import Pipeline

EVAL_RECORDINGS = "eval-recordings"
"""<out>/eval-recordings/<stage>/: the recordings of the evaluations (one folder per evaluation stage)."""


def demos_key(prompt_style: str, episodes: int | None = None) -> str:
    """The results' key of a demonstration set (``episodes``: one other than --train-episodes)."""
    return f"expert demonstrations ({prompt_style}" + (f", {episodes} episodes)" if episodes else ")")


def write_report(pipe: Pipeline, wall_s: float) -> dict[str, Path]:
    """The report of ``pipe``'s run (report.md, report.json, figures) and its pipeline.json; the report's paths."""
    from vlnav.services import evaluator  # its write_report, beside this module's own
    from vlnav.services.evaluator import plot_dagger_curve

    cfg = pipe.cfg
    variants = pipe.settings()
    bases = pipe.dagger_bases()
    curve_only = {student_label(v, s) for b in bases for v in pipe.dagger_variants(b)[:-1] for s in range(cfg.bc_seeds)}
    results = {
        k: v
        for k, v in pipe.results.items()
        if not k.startswith(("expert demonstrations", "DAgger episodes")) and k not in curve_only
    }
    groups = {v.label: [student_label(v, s) for s in range(cfg.bc_seeds)] for v in variants}
    # The claims rest on the student against each control (and DAgger against BC), and on each setting
    # against the expert.
    # A control tests the paper's student; a student with memory or DAgger is tested against it.
    improved = [c for c in variants if c.method != "bc" or c.context > 1]
    comparisons = [(PAPER_VARIANT.label, c.label) for c in variants[1:] if c not in improved]
    comparisons += [(c.label, PAPER_VARIANT.label) for c in improved]
    # DAgger against BC given as many expert episodes; with memory, also against DAgger without it.
    lasts = [pipe.dagger_variants(b)[-1] for b in bases]
    comparisons += [(d.label, b.label) for d, b in zip(lasts, pipe.budget_variants(), strict=True)]
    comparisons += [(d.label, lasts[0].label) for d in lasts[1:]]
    comparisons += [(v.label, pipe.expert_label) for v in variants]
    histories = {
        lab: Path(t["checkpoint"]) / "bc_loss.csv"
        for lab, t in pipe.trained.items()
        if t["setting"] == PAPER_VARIANT.label and (Path(t["checkpoint"]) / "bc_loss.csv").is_file()
    }
    demos = {k: _demo_summary(v) for k, v in pipe.results.items() if k.startswith("expert demonstrations")}
    prints = {
        "demonstrations": {
            f"{t['setting']} ({Path(t['data']).name})": t["data_sha256"]
            for t in pipe.trained.values()
            if t["seed"] == 0 and t.get("data_sha256")
        },
        "checkpoints": {lab: t["weights_sha256"] for lab, t in pipe.trained.items()},
    }
    extras: dict[str, Any] = {
        "wall_time_s": round(wall_s, 1),
        "bus_run": pipe.run,
        "stage_times_s": dict(pipe.ui.times),
        "demonstrations": demos,
        "students": pipe.trained,
        "pipeline_config": to_dict(cfg),
    }
    if pipe.ledger.reused:
        extras["stages_reused"] = list(pipe.ledger.reused)
    if cfg.dagger_iterations and cfg.dagger_online:
        pipe.notes.insert(0, dagger.ONLINE_NOTE)
    if pipe.notes:
        extras["notes"] = list(pipe.notes)
    meta = pipeline_meta(cfg, demos, pipe.trained, pipe.batching)
    first = pipe.ledger.report
    if pipe.ledger.reused and not pipe.ledger.recorded and first.get("date"):
        # Every stage reused: these are the results of the run that computed them, so its date and wall
        # time stand (the stage times are its too); this command's own are kept beside them.
        extras["resumed"] = {"date": meta["date"], "wall_time_s": extras["wall_time_s"]}
        meta["date"], extras["wall_time_s"] = first["date"], first["wall_time_s"]
    else:
        pipe.ledger.record_report(meta["date"], extras["wall_time_s"])
    figures = pictures(pipe, variants)
    if cfg.dagger_iterations:
        budget = dagger.episode_budget(cfg)
        chains = []
        for b, bc in zip(bases, pipe.budget_variants(), strict=True):
            key = "dagger" if b.context == 1 else "dagger_memory"
            extras[key] = dagger_curve(pipe, b)
            extras[f"bc_at_{key}_episodes"] = curve_point(pipe, bc, budget)
            chains.append(
                (pipe.dagger_variants(b)[-1].label.split(",")[0], extras[key], extras[f"bc_at_{key}_episodes"])
            )
        curve = plot_dagger_curve(pipe.out / "dagger_curve.png", chains, meta["is_tiny"])
        figures["dagger_curve_png"] = (
            curve,
            "DAgger's learning curve: success of each iteration's students (dots: BC seeds; line: their mean) "
            "against the expert labels they learnt from; iteration 0 is BC on the demonstrations; the diamond is "
            "BC on as many expert episodes as DAgger's"
            + (
                "; with memory: the chain that starts from the student with memory, in its own colour."
                if len(chains) > 1
                else "."
            ),
        )
    paths = evaluator.write_report(
        pipe.out,
        results,
        meta,
        extras=extras,
        expert_label=pipe.expert_label,
        groups=groups,
        comparisons=comparisons,
        bc_histories=histories,
        fingerprints=prints,
        figures=figures,
        controls=pipe.cfg.controls,
    )
    (pipe.out / "pipeline.json").write_text(
        json.dumps({"report": {k: str(p) for k, p in paths.items()}, **extras}, indent=2, default=str)
    )
    return paths


def dagger_curve(pipe: Pipeline, base: Variant = PAPER_VARIANT) -> list[dict[str, Any]]:
    """Per iteration 0..N of the chain from ``base``: the expert labels used (mean over BC seeds) and each
    seed's success rate."""
    points = []
    for i, v in enumerate([base, *pipe.dagger_variants(base)]):
        beta = dagger.beta(pipe.cfg, i) if i else 1.0
        points.append({"iteration": i, "beta": beta, **curve_point(pipe, v)})
    return points


def curve_point(pipe: Pipeline, v: Variant, episodes: int | None = None) -> dict[str, Any]:
    """A setting's expert labels (mean over BC seeds; BC's: its demonstrations' transitions) and each BC
    seed's success rate."""
    labs = [student_label(v, k) for k in range(pipe.cfg.bc_seeds)]
    demo_labels = sum(int(r["steps"]) for r in pipe.results[demos_key("spatial", episodes)])
    used = [pipe.trained[lab].get("labels", demo_labels) for lab in labs]
    rates = [sum(r["outcome"] == "success" for r in pipe.results[lab]) / len(pipe.results[lab]) for lab in labs]
    return {"labels": sum(used) / len(used), "success_rates": rates}


def pictures(pipe: Pipeline, variants: list[Variant]) -> dict[str, tuple[Path, str]]:
    """Where each policy went (from the evaluations' recordings, seed 0 of each setting) and, with
    --videos K, K episode videos per setting; nothing when the evaluations were not recorded."""
    from vlnav.services.evaluator import trajectory_grid

    stages = {pipe.expert_label: "eval-expert"}
    stages |= {v.label: f"eval-{v.slug}-seed0" for v in variants}
    recordings = {
        label: [folder]
        for label, stage in stages.items()
        if (folder := pipe.out / EVAL_RECORDINGS / stage).is_dir() and any(folder.glob("*.mcap"))
    }
    if not recordings:
        return {}
    task = get_profile(pipe.cfg.profile)
    figures = {
        "trajectories_png": (
            trajectory_grid(recordings, pipe.out / "trajectories.png", task),
            "Where each policy went (top view; BC seed 0 of each setting): paths coloured by how the episode "
            "ended, start poses as arrows, the spheres with their success radius.",
        )
    }
    if pipe.cfg.videos:
        from vlnav.services.evaluator import episode_videos

        videos = episode_videos(recordings, pipe.out / "videos", pipe.cfg.videos, task=task, overwrite=True)
        for label, files in videos.items():
            for i, f in enumerate(files):
                figures[f"video {label} {i}"] = (f, f"Episode video: {label} ({f.name})")
    return figures


def _demo_summary(records: list[dict[str, Any]]) -> dict[str, Any]:
    from vlnav.services.evaluator import summarize

    s = summarize(records)
    return {
        "episodes": s["n"],
        "successes": s["successes"],
        "success_rate": s["success_rate"],
        "steps_mean": s["steps_success"]["mean"],
        "steps_total": int(sum(r["steps"] for r in records)),
    }


def _step_limit_text(cfg: PipelineConfig, task: Any) -> str:
    limit = f"{cfg.max_episode_steps or task.max_steps} policy steps at {task.policy_rate_hz:g} Hz"
    if cfg.max_episode_steps and cfg.max_episode_steps != task.max_steps:
        return f"{limit} (--max-episode-steps, ours; the profile's: {task.max_steps})"
    return limit


AUTHORS_TRANSITIONS = 156_672
"""Transitions the authors recorded for BC (reference-code.md): sampled PPO actions over about 1,400 episodes."""


def pipeline_meta(
    cfg: PipelineConfig,
    demos: Mapping[str, Mapping[str, Any]] | None = None,
    trained: Mapping[str, Mapping[str, Any]] | None = None,
    batching: set[str] | None = None,
) -> dict[str, Any]:
    """The report's settings: every choice that decides the result, stated as the run made it (``batching``:
    how its encoders called their model, as they said on the bus)."""
    from vlnav.common import __version__

    task = get_profile(cfg.profile)
    unit = "deg of bearing" if task.direction_rule == "angle" else "m of sideways offset"
    demos = demos or {}
    spatial = demos.get("expert demonstrations (spatial)", {})
    trained = trained or {}
    first = next(iter(trained.values()), {})
    recipe = first.get("recipe", {})
    from vlnav.services.encoder import batching_text, deterministic_rows, resolve_device

    if batching:
        batching_stated = "; ".join(sorted(batching))
    else:  # no encoder ran in this run (its stages reused): what the settings ask for (encoders on device auto)
        rows = (
            deterministic_rows(cfg.encoder.model, DETERMINISTIC_ROWS, resolve_device("auto"))
            if cfg.encoder.deterministic
            else 0
        )
        batching_stated = batching_text(rows)
    return {
        "model": cfg.encoder.model,
        "is_tiny": cfg.encoder.model.startswith("tiny-"),
        "profile": cfg.profile,
        "prompt_style": "spatial (paper); controls: color-only, text-only, image-only" if cfg.controls else "spatial",
        "seed": cfg.eval_seed,
        "train_episodes": cfg.train_episodes,
        "eval_episodes": cfg.eval_episodes,
        "vlnav_version": __version__,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": describe(),
        "instruction update": str(task.instruction_update),
        "direction rule": f"{task.direction_rule}: 'ahead' within ±{task.direction_threshold:g} {unit}",
        "success": f"robot centre within {task.success_radius_m:g} m of the target's centre (planar)",
        "step limit": _step_limit_text(cfg, task),
        "wrong sphere ends the episode": task.wrong_sphere_ends,
        "expert": cfg.expert_policy,
        "expert actions": cfg.expert_actions if cfg.expert_policy == "ppo" else "deterministic",
        "demonstrations": (
            f"{cfg.train_episodes} episodes, {spatial.get('steps_total', '?')} transitions (seed {cfg.train_seed}); "
            f"the authors: {AUTHORS_TRANSITIONS:,} sampled transitions, about 1,400 episodes"
        ),
        "BC recipe": _recipe_text(cfg, recipe),
        "BC seeds": f"{cfg.bc_seeds} (0..{cfg.bc_seeds - 1}) per setting",
        "encoder": encoder_description(cfg.encoder.model),
        "encoder input": _encoder_input(cfg.encoder.model),
        "encoder batching": batching_stated,
        # The services (children) compute every figure, with the launcher's thread count.
        COMPUTED_ON: compute_identity(threads=child_threads()),
        "sim workers x envs": f"{cfg.num_workers} x {cfg.num_envs or 'auto'}",
        **(_dagger_settings(cfg, trained, demos) if cfg.dagger_iterations else {}),
        **(
            {
                "student with memory (ours)": (
                    f"input: the last {cfg.context} joint embeddings of the episode side by side, newest first "
                    "(the first one repeated before the episode's first step); the same BC recipe and demonstrations"
                )
            }
            if cfg.context > 1
            else {}
        ),
    }


def _dagger_settings(
    cfg: PipelineConfig, trained: Mapping[str, Mapping[str, Any]], demos: Mapping[str, Mapping[str, Any]]
) -> dict[str, str]:
    """DAgger's rows of the settings table (ours, not the paper's)."""

    def used(base: Variant) -> str:
        """Expert labels of the last iteration's students of the chain from ``base``."""
        last = dagger.variant(base, cfg.dagger_iterations, cfg.dagger_online).label
        labels = [t["labels"] for t in trained.values() if t["setting"] == last]
        return f"{sum(labels) / len(labels):,.0f} expert labels per DAgger student (mean over seeds)" if labels else "?"

    budget = dagger.episode_budget(cfg)
    steps = demos.get(demos_key("spatial", budget), {}).get("steps_total", "?")
    learnt = (
        "online: `vlnav learner serve` started from the previous student, its buffer prefilled with every label "
        f"so far, learnt from every streamed pair ({cfg.epochs} uses per sample, an update every "
        f"{cfg.dagger_publish_every} steps) while the student swapped its updates in; NOT bit-for-bit repeatable "
        "(swaps land at timing-dependent steps)"
        if cfg.dagger_online
        else "BC retrained on every label so far"
    )
    rows = {
        "DAgger (ours)": (
            f"{cfg.dagger_iterations} iterations x {cfg.dagger_episodes} episodes (seed train seed + 100 i), "
            f"beta_i = {cfg.dagger_beta:g}^i, {learnt}; {used(PAPER_VARIANT)}"
        ),
        "BC at DAgger's episodes (ours)": (
            f"{budget} expert demonstration episodes of seed {cfg.train_seed} (the first {cfg.train_episodes} are "
            f"the demonstrations'), {steps} transitions"
        ),
    }
    if cfg.context > 1:
        rows["DAgger with memory (ours)"] = (
            f"the same iterations and episodes from the student with memory, BC with the last {cfg.context} "
            f"embeddings retrained on its own chain's labels; {used(memory_variant(cfg.context))}; BC with memory at DAgger's episodes "
            "beside it"
        )
    return rows


def _recipe_text(cfg: PipelineConfig, recipe: Mapping[str, Any]) -> str:
    if not recipe:
        return f"{cfg.epochs} epochs"
    hidden = ",".join(str(h) for h in recipe.get("hidden_sizes", [])) or "linear"
    return (
        f"MLP {hidden}, Adam lr {recipe.get('lr')} ({recipe.get('lr_schedule')}), batch {recipe.get('batch_size')}, "
        f"{cfg.epochs} epochs = {recipe.get('gradient_steps', '?')} gradient steps, standardised inputs: "
        f"{recipe.get('standardize')}, {100 * float(recipe.get('val_fraction', 0)):.0f} % of episodes held out "
        "(the epoch of lowest validation loss kept)"
    )


def encoder_description(model: str) -> str:
    """What the encoder is, in the words a report uses: a stand-in is named as one."""
    from vlnav.services.encoder import KEPT_NAMES, SO400M_LAYERS, is_tiny_name, kept_label, so400m_layers

    if model in KEPT_NAMES:
        return f"{model}: {kept_label(model)}, not Google's SigLIP"
    if is_tiny_name(model):
        return f"{model}: a tiny model with seeded random weights built by vlnav (a stand-in that tests the system)"
    layers = so400m_layers(model)
    if layers:
        depth = "" if layers == SO400M_LAYERS else f", its first {layers} of {SO400M_LAYERS} layers"
        return f"{model}: the So400M architecture with random weights{depth} (for speed only)"
    return model


def _encoder_input(model: str) -> str:
    """The encoder's input size: a tiny model's spec, else the processor config of its directory."""
    from vlnav.services.encoder import TINY_SPECS, model_source, so400m_config, so400m_layers

    camera = "resized from the 256 px camera"
    spec = TINY_SPECS.get(model)
    if spec is not None:
        return f"{spec.image_size_px} px ({camera})"
    if so400m_layers(model):
        return f"{so400m_config(1).vision_config.image_size} px ({camera})"
    try:
        path = model_source(model).path
        size = json.loads((Path(path) / "preprocessor_config.json").read_text())["size"] if path else None
    except (ValueError, OSError, KeyError, TypeError):
        size = None
    side = size.get("height", size.get("shortest_edge")) if isinstance(size, dict) else size
    return f"{side} px ({camera})" if side else f"the model processor's size ({camera})"
