"""`vlnav encoder pretrain`: a short pretraining end to end (reloaded through load_encoder, bit for bit for a seed),
captions that agree with the rendered geometry, the kept sim-siglip and its fingerprint, one-line errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner
from vlnav_testing import bad_options, user_error

from vlnav.common import fingerprint
from vlnav.common.task import get_profile
from vlnav.services.cli import app
from vlnav.services.encoder import captions as cap
from vlnav.services.encoder import kept
from vlnav.services.encoder.backends import load_encoder
from vlnav.services.encoder.corpus import SIDES, EgoCamera, facts
from vlnav.services.encoder.pretrain import MARKER_FILE, PretrainConfig, pretrain
from vlnav.services.encoder.sources import ModelUnavailableError, resolve

TINY_RUN = dict(
    frames=48, eval_frames=24, steps=3, batch=8, width=32, layers=1, text_layers=1, image_size=64, threads=1
)


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("pretrain")
    outs = []
    for name in ("a", "b"):
        # Separate corpus files: the frames are rendered twice, so the whole path is repeated, not only the fit.
        cfg = PretrainConfig(out=root / name, corpus=root / f"corpus-{name}.npz", progress=False, **TINY_RUN)
        pretrain(cfg, echo=lambda line: None)
        outs.append(cfg.out)
    return outs[0], outs[1]


def test_a_short_pretraining_writes_a_loadable_checkpoint_that_embeds_a_frame(two_runs: tuple[Path, Path]) -> None:
    out = two_runs[0]
    for name in ("config.json", "model.safetensors", "tokenizer.json", "README.md", "loss.csv", "loss.png"):
        assert (out / name).is_file(), name
    info = json.loads((out / MARKER_FILE).read_text())
    assert info["config"]["steps"] == 3 and info["parameters"] > 0
    assert len((out / "loss.csv").read_text().splitlines()) == 1 + 3
    card = (out / "README.md").read_text()
    assert "pretrained by vlnav" in card and f"{info['parameters']:,} parameters" in card
    assert "nearest sphere in view" in card
    # Its side metrics and gates: a 3-step model meets none of the gates, and says so (it is saved all the same).
    assert "## Side metrics" in card and "## Gates" in card and "not fit to be made the default" in card
    assert len(info["gates"]) == 5 and not any(g["met"] for g in info["gates"])
    assert info["side_metrics"]["text_side_distance"]["pairs"]["left-right"]["min"] >= 0
    enc = load_encoder(str(out), embedding_kind="joint")
    assert enc.family == "siglip" and not enc.is_tiny and enc.image_size_px == 64
    frame = EgoCamera(get_profile("paper")).render(-1.0, 0.0, 0.0)[0][None]
    text = "The target is the red ball which is to your left. Move toward the ball."
    emb = enc.encode(frame, [text])
    assert emb.shape == (1, 32) and np.isfinite(emb).all()
    assert abs(float(np.linalg.norm(emb)) - 1.0) < 1e-5
    # Every word of the task's instructions is in the tokenizer's vocabulary.
    tok = enc._processor.tokenizer
    assert tok.unk_token_id not in tok(text)["input_ids"]


def test_a_seed_repeats_bit_for_bit(two_runs: tuple[Path, Path]) -> None:
    a, b = (json.loads((p / MARKER_FILE).read_text())["model_safetensors_sha256"] for p in two_runs)
    assert a == b == fingerprint.of_file(two_runs[1] / "model.safetensors")
    assert (two_runs[0] / "loss.csv").read_text().split("\n")[1].split(",")[:2] == (
        two_runs[1] / "loss.csv"
    ).read_text().split("\n")[1].split(",")[:2]


def _arena_task():
    # Robot at the origin facing +x: red ahead-left, green ahead-right, blue straight ahead (nearest), yellow
    # behind the robot and pink beside it (both out of the 115 deg view).
    return get_profile("paper").with_overrides(
        sphere_xy_m=((1.0, 0.45), (1.0, -0.45), (0.9, 0.0), (-1.0, 0.0), (0.0, 1.0))
    )


def test_captions_agree_with_the_geometry() -> None:
    task = _arena_task()
    cam = EgoCamera(task)
    try:
        rgb, counts = cam.render(0.0, 0.0, 0.0)
    finally:
        cam.close()
    dist, bearing, side = facts(task, np.array([0.0, 0.0, 0.0]))
    pixels = counts * (128 / task.image_size_px) ** 2
    strict, loose = cap.views(pixels, dist, side)
    red, green, blue, yellow, pink = range(5)
    assert strict.visible == (True, True, True, False, False)
    assert [SIDES[strict.side[k]] for k in (red, green, blue)] == ["left", "right", "ahead"]
    assert strict.nearest == blue
    # The red sphere's pixels are in the left half of the image: the caption's side is the picture's.
    red_px = np.argwhere((rgb[..., 0] > 150) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60))
    assert len(red_px) and red_px[:, 1].mean() < task.image_size_px / 2
    names = task.sphere_names
    rng = np.random.default_rng(0)
    for mode in cap.CAPTION_MODES:
        texts = {cap.draw(strict, mode, rng).text(names) for _ in range(300)}
        assert not any("yellow" in t or "pink" in t for t in texts), texts
        if mode == "spatial":
            assert "the red ball is to your left." in texts and "the green ball is to your right." in texts
            assert "the nearest ball is blue." in texts
            assert "The target is the blue ball which is straight ahead. Move toward the ball." in texts
        else:
            assert not any(w in t.split() for t in texts for w in ("left", "right", "ahead", "nearest", "near", "far"))
            assert "Go to the red ball." in texts
    assert cap.truth(cap.Caption("side", red, SIDES.index("left")), strict, loose) == 1
    assert cap.truth(cap.Caption("side", red, SIDES.index("right")), strict, loose) == -1
    assert cap.truth(cap.Caption("has", yellow), strict, loose) == -1
    # Mirrored, the red sphere is on the right.
    flipped, _ = cap.views(pixels, dist, side, flip=True)
    assert SIDES[flipped.side[red]] == "right"


def test_a_faint_sphere_leaves_its_statements_undecided() -> None:
    pixels = np.array([cap.MIN_PIXELS * 4, (cap.MIN_PIXELS + cap.FAINT_PIXELS) / 2, 0, 0, 0])
    strict, loose = cap.views(pixels, np.array([2.0, 0.5, 1, 1, 1]), np.zeros(5, np.int8))
    assert cap.truth(cap.Caption("has", 0), strict, loose) == 1
    assert cap.truth(cap.Caption("has", 1), strict, loose) == 0
    assert cap.truth(cap.Caption("nearest", 0), strict, loose) == 0  # the faint one is nearer
    assert cap.truth(cap.Caption("has", 2), strict, loose) == -1


def test_the_kept_model_matches_its_fingerprint_and_embeds() -> None:
    model = kept.KEPT_MODELS["sim-siglip"]
    path = kept.kept_dir("sim-siglip")
    assert fingerprint.of_file(path / "model.safetensors") == model.sha256
    info = json.loads((path / MARKER_FILE).read_text())
    assert info["model_safetensors_sha256"] == model.sha256 and info["parameters"] == model.parameters
    assert info["config"]["image_size"] >= 128
    assert resolve("sim-siglip").description == kept.label("sim-siglip")
    enc = load_encoder("sim-siglip", embedding_kind="joint")
    assert "pretrained by vlnav on this arena" in enc.description and f"{model.parameters:,}" in enc.description
    assert sum(p.numel() for p in enc._net.parameters()) == model.parameters
    frame = EgoCamera(get_profile("paper")).render(-1.0, 0.0, 0.0)[0][None]
    assert np.isfinite(enc.encode(frame, ["Go to the red ball."])).all()


def test_the_default_kept_model_met_every_gate_and_the_first_stays_loadable() -> None:
    """A model that misses a gate is saved but not made the default (issue 30): the default's card records the
    gates its pretraining measured; the first recipe stays loadable by its own name."""
    info = json.loads((kept.kept_dir("sim-siglip") / MARKER_FILE).read_text())
    assert len(info["gates"]) == 5 and all(g["met"] for g in info["gates"])
    assert info["config"]["side_labels"] == "angle" and info["config"]["side_choice"] > 0
    old = kept.KEPT_MODELS["sim-siglip-1"]
    assert fingerprint.of_file(kept.kept_dir("sim-siglip-1") / "model.safetensors") == old.sha256
    assert resolve("sim-siglip-1").description == kept.label("sim-siglip-1") != kept.label("sim-siglip")
    from vlnav.common.task import instruction

    paper = get_profile("paper")
    for name, low, high in (("sim-siglip-1", 0.999, 1.0001), ("sim-siglip", -1.0, 0.8)):
        u = load_encoder(name, embedding_kind="text").encode(
            None, [instruction(paper, "red", d) for d in ("left", "right")]
        )
        u = u / np.linalg.norm(u, axis=1, keepdims=True)
        # The first recipe's collapse, kept as it was; the default's gate (cos(left, right) < 0.8).
        assert low < float(u[0] @ u[1]) < high, name


def test_a_changed_kept_model_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    copy = tmp_path / "sim-siglip"
    shutil.copytree(kept.MODELS_DIR / "sim-siglip", copy)
    with open(copy / "model.safetensors", "r+b") as fh:
        fh.seek(-1, 2)
        last = fh.read(1)
        fh.seek(-1, 2)
        fh.write(bytes([last[0] ^ 1]))
    monkeypatch.setattr(kept, "MODELS_DIR", tmp_path)
    with pytest.raises(ModelUnavailableError, match="has sha256"):
        resolve("sim-siglip")


@bad_options(
    (["--patch-size", "7"], "error: --patch-size 7 does not divide --image-size 128"),
    (["--captions", "fancy"], "captions"),
    (["--family", "clip"], "family"),
    (["--steps", "0"], "error: --steps must be an int >= 1, got 0"),
    (["--batch", "64", "--frames", "10"], "error: --batch 64 is more than --frames 10"),
    (["--lr", "-1"], "error: --lr must be a positive number, got -1.0"),
    (["--twins", "--batch", "7"], "error: --twins needs an even --batch (a frame and its flip), got 7"),
    (["--side-margin", "1.5"], "error: --side-margin must be in [-1, 1) (0: off), got 1.5"),
    (["--side-choice", "-1"], "error: --side-choice must be a weight in [0, 100] (0: off), got -1.0"),
    (["--side-labels", "offset"], "side-labels"),
)
def test_bad_options_are_one_line_and_exit_2(tmp_path: Path, args: list[str], message: str) -> None:
    assert message in user_error(app, ["encoder", "pretrain", "--out", str(tmp_path / "m"), *args])
    assert not (tmp_path / "m").exists()


def test_a_missing_out_is_named() -> None:
    result = CliRunner().invoke(app, ["encoder", "pretrain"])
    assert result.exit_code == 2 and "--out" in result.output


def test_the_encoder_service_keeps_its_options_beside_the_subcommand() -> None:
    result = CliRunner().invoke(app, ["encoder", "--kind", "text", "--print-config"])
    assert result.exit_code == 0 and '"embedding_kind": "text"' in result.output
    result = CliRunner().invoke(app, ["encoder", "--max-batch", "0"])
    assert result.exit_code == 2 and "max_batch must be >= 1, got 0" in result.output


def test_probe_retrieval_on_a_pretrained_directory(two_runs: tuple[Path, Path], tmp_path: Path) -> None:
    result = CliRunner().invoke(
        app, ["probe", "retrieval", "--model", str(two_runs[0]), "--frames", "12", "--out", str(tmp_path)]
    )
    assert result.exit_code == 0, result.output
    data = json.loads((tmp_path / "retrieval.json").read_text())
    assert data["captions"] == "spatial" and data["frames"] == 12 and data["image_size_px"] == 64
    assert data["colour_frames"] + 0 <= 12 and 0.0 <= (data["colour_or_none"] or 0.0) <= 1.0
    assert "nearest colour" in result.output
    bad = CliRunner().invoke(app, ["probe", "retrieval", "--frames", "0"])
    assert bad.exit_code == 2 and "--frames must be an int >= 1, got 0" in bad.output


def test_a_stop_request_ends_the_run_and_writes_nothing(two_runs: tuple[Path, Path], tmp_path: Path) -> None:
    import threading

    from vlnav.common.errors import RuntimeFailure

    stop = threading.Event()
    stop.set()
    corpus = two_runs[0].parent / "corpus-a.npz"
    cfg = PretrainConfig(out=tmp_path / "m", corpus=corpus, progress=False, **TINY_RUN)
    with pytest.raises(RuntimeFailure, match="stopped at step 0 of 3"):
        pretrain(cfg, echo=lambda line: None, stop=stop)
    assert not cfg.out.exists()


def test_mirror_twins_and_the_side_term_train_and_say_so(tmp_path: Path) -> None:
    """--twins and --side-margin: a short run trains and says so in its card (the levers of issue 30; their
    effect is measured in docs/encoder.md, not here)."""
    cfg = PretrainConfig(
        out=tmp_path / "t", corpus=tmp_path / "c.npz", progress=False, twins=True, side_margin=0.5, **TINY_RUN
    )
    pretrain(cfg, echo=lambda line: None)
    card = (tmp_path / "t" / "README.md").read_text()
    assert "as mirror twins in every batch" in card and "--twins \\\n  --side-margin 0.5 --side-choice 1" in card
    assert json.loads((tmp_path / "t" / MARKER_FILE).read_text())["config"]["twins"] is True


def test_the_side_choice_term_and_angle_labels_train_and_say_so(tmp_path: Path) -> None:
    cfg = PretrainConfig(
        out=tmp_path / "c",
        corpus=tmp_path / "c.npz",
        progress=False,
        side_margin=0.5,
        side_choice=1.0,
        side_labels="angle",
        **TINY_RUN,
    )
    pretrain(cfg, echo=lambda line: None)
    card = (tmp_path / "c" / "README.md").read_text()
    assert "--side-margin 0.5 --side-choice 1 --side-labels angle" in card
    assert "by the bearing the image shows" in card and "side-choice term of weight 1" in card


def test_angle_labels_follow_the_bearing_the_image_shows() -> None:
    from vlnav.services.encoder.corpus import Corpus
    from vlnav.services.encoder.pretrain import relabel_by_angle

    bearing = np.array([[20.0, -20.0, 5.0, -14.9]], np.float32)
    corpus = Corpus(
        images=np.zeros((1, 4, 4, 3), np.uint8),
        pixels=np.ones((1, 4), np.float32),
        distance_m=np.ones((1, 4), np.float32),
        bearing_deg=bearing,
        side=np.zeros((1, 4), np.int8),  # the offset rule's answer, here all "left"
        profile=np.zeros(1, np.int8),
        pose=np.zeros((1, 3), np.float32),
        heldout=np.zeros(1, bool),
        colours=("red", "green", "blue", "yellow"),
        profiles=("reference",),
    )
    assert [SIDES[s] for s in relabel_by_angle(corpus).side[0]] == ["left", "right", "ahead", "ahead"]


def test_the_side_choice_term_rewards_the_true_side_caption() -> None:
    """The term is the cross-entropy of each decided sphere's side among its colour's three side captions: an
    image embedding equal to the true caption's scores lower than one equal to its left-right twin, and a
    faint sphere (in view only by the loose reading) is left out."""
    import torch
    from transformers import SiglipModel

    from vlnav.services.encoder.pretrain import Texts, build_config, build_processor, side_choice_term

    cfg = PretrainConfig(out=Path("unused"), **TINY_RUN)
    torch.manual_seed(0)
    model = SiglipModel(build_config(cfg)).eval()
    texts = Texts(build_processor(cfg.image_size).tokenizer)
    colours = ("red", "green", "blue")
    left, right = SIDES.index("left"), SIDES.index("right")
    strict = cap.View((True, False, False), (left, 1, 1), (True, False, False), 0)
    with torch.no_grad():
        q = torch.nn.functional.normalize(
            model.text_model(input_ids=texts.ids([c.text(colours) for c in cap.side_queries(0)])).pooler_output, dim=-1
        )
        scale = torch.tensor(10.0)
        true = side_choice_term(q[left : left + 1], scale, model, texts, [(strict, strict)], colours)
        twin = side_choice_term(q[right : right + 1], scale, model, texts, [(strict, strict)], colours)
        faint = cap.View((True, True, False), (left, left, 1), (True, False, False), 0)
        only_red = side_choice_term(q[left : left + 1], scale, model, texts, [(strict, faint)], colours)
        none = side_choice_term(
            q[left : left + 1],
            scale,
            model,
            texts,
            [(cap.View((False,) * 3, (1,) * 3, (False,) * 3, -1),) * 2],
            colours,
        )
    assert float(true) < float(twin)
    assert float(only_red) == pytest.approx(float(true))
    assert float(none) == 0.0


def test_the_side_term_reads_each_caption_beside_its_left_right_twin() -> None:
    from vlnav.services.encoder.pretrain import side_twin

    assert side_twin("the red ball is to your left and near, the blue ball is to your right and far.") == (
        "the red ball is to your right and near, the blue ball is to your left and far."
    )
    assert side_twin("The target is the red ball which is to your left. Move toward the ball.").endswith(
        "to your right. Move toward the ball."
    )
    assert side_twin("the red ball is straight ahead.") is None and side_twin("no ball in view.") is None
