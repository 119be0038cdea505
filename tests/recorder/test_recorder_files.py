"""A recorded run read back by an independent reader (mcap + mcap-protobuf-support), the dataset reader,
and counted against what the test-side publisher sent."""

from __future__ import annotations

import collections
import json

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from vlnav_testing import LAYOUT, layout_topics

from vlnav.common import messages
from vlnav.common.messages import ObsBatch
from vlnav.common.task import get_profile

# The recorded run's shape (tests/recorder/conftest.py).
ENVS, STEPS, IMAGE_PX, RUN = 4, 40, 64, "rectest"


def _decoded(path, topics=None):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()], validate_crcs=True)
        for _schema, channel, message, decoded in reader.iter_decoded_messages(topics=topics, log_time_order=True):
            yield channel.topic, message, decoded


def test_per_topic_counts_match_what_was_published(recorded):
    pub = recorded.published["counts"]
    got = recorded.summary["received"]
    assert got == {
        "/bus/obs/w0": pub["obs"],
        "/bus/emb/w0": pub["emb"],
        "/bus/act/expert/w0": pub["act"],
        "/bus/episode/w0": pub["episode"],
    }
    assert pub["obs"] == STEPS
    # And the file holds exactly that many bus messages per channel.
    with open(recorded.files[0], "rb") as f:
        summary = make_reader(f).get_summary()
    by_topic = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    for topic, n in got.items():
        assert by_topic[topic] == n


def test_every_channel_is_decodable_by_foxglove(recorded):
    with open(recorded.files[0], "rb") as f:
        summary = make_reader(f).get_summary()
    for channel in summary.channels.values():
        sch = summary.schemas[channel.schema_id]
        assert (channel.message_encoding, sch.encoding) in {("protobuf", "protobuf"), ("json", "jsonschema")}, (
            channel.topic,
            channel.message_encoding,
            sch.encoding,
        )
        assert sch.data, channel.topic


def test_independent_reader_decodes_images_transforms_and_scene(recorded):
    path = recorded.files[0]
    obs = {}
    for _topic, _m, d in _decoded(path, ["/bus/obs/w0"]):
        o = messages.decode(d.payload, expect=ObsBatch)
        obs[o.t_ns] = o
    assert len(obs) == STEPS
    images = collections.Counter()
    for topic, _m, img in _decoded(path, [f"/env/w0/{i}/camera" for i in range(ENVS)]):
        env = int(topic.split("/")[3])
        o = obs[img.timestamp.ToNanoseconds()]
        assert (img.width, img.height, img.encoding, img.frame_id) == (IMAGE_PX, IMAGE_PX, "rgb8", f"w0/{env}/camera")
        assert img.data == o.images[env].tobytes()
        images[env] += 1
    assert images == {i: STEPS for i in range(ENVS)}
    n_tf = collections.Counter()
    for topic, _m, tfs in _decoded(path, [f"/env/w0/{i}/tf" for i in range(ENVS)]):
        env = int(topic.split("/")[3])
        o = obs.get(tfs.transforms[0].timestamp.ToNanoseconds())
        if o is None:  # the start pose of the env's first episode, from its start event
            assert n_tf[env] == 0, "a start pose comes before any observation"
            n_tf[env] += 1
            continue
        chain = [(t.parent_frame_id, t.child_frame_id) for t in tfs.transforms]
        name = f"w0/{env}"
        assert chain == [
            ("world", f"{name}/world"),
            (f"{name}/world", f"{name}/base_link"),
            (f"{name}/base_link", f"{name}/camera"),
        ]
        base = tfs.transforms[1]
        s = o.state[env]
        np.testing.assert_allclose([base.translation.x, base.translation.y, base.translation.z], s[:3], atol=1e-6)
        np.testing.assert_allclose(
            [base.rotation.w, base.rotation.x, base.rotation.y, base.rotation.z], s[3:7], atol=1e-6
        )
        n_tf[env] += 1
    # One per observation, and one more per env for the start pose of its first episode (before any image).
    assert n_tf == {i: STEPS + 1 for i in range(ENVS)}
    arena = {}
    for _t, _m, upd in _decoded(path, ["/arena"]):
        arena = {e.id: e for e in upd.entities}  # the latest message holds every env's arena
    task = get_profile("paper")
    assert set(arena) == {f"w0/{i}/{part}" for i in range(ENVS) for part in ("floor", "arena")}
    for env in range(ENVS):
        a = arena[f"w0/{env}/arena"]
        assert a.frame_id == arena[f"w0/{env}/floor"].frame_id == f"w0/{env}/world"
        assert len(a.cubes) == 4 and len(a.spheres) == task.num_spheres  # the 4 walls
        assert len(arena[f"w0/{env}/floor"].cubes) == 1
        np.testing.assert_allclose([(s.pose.position.x, s.pose.position.y) for s in a.spheres], task.sphere_xy_m)
    # The target each env shows last: that of its latest observation or episode start, whichever came later.
    last_target = {}
    for _topic, _m, d in _decoded(path, ["/bus/obs/w0", "/bus/episode/w0"]):
        msg = messages.decode(d.payload)
        if isinstance(msg, ObsBatch):
            last_target.update({int(e): int(t) for e, t in zip(msg.env_ids, msg.targets, strict=True)})
        elif msg.event == "start":
            last_target[msg.env_id] = msg.target
    for env in range(ENVS):
        entities, path_points = {}, []
        name = f"w0/{env}"
        for _t, _m, upd in _decoded(path, [f"/env/w0/{env}/scene"]):
            entities = {e.id: e for e in upd.entities}  # each message is the whole env
            assert {f"{name}/robot", f"{name}/target"} <= set(entities)
            if f"{name}/path" in entities:
                path_points.append(len(entities[f"{name}/path"].lines[0].points))
        # The last episode has just started (no path yet); earlier messages drew the path as it grew.
        assert path_points and max(path_points) >= 10
        target = entities[f"{name}/target"]
        tx, ty = task.sphere_xy_m[last_target[env]]
        assert (target.cylinders[0].pose.position.x, target.cylinders[0].pose.position.y) == pytest.approx((tx, ty))
        assert target.frame_id == f"{name}/world" and len(target.texts) == 1
        assert entities[f"{name}/robot"].frame_id == f"{name}/base_link"


def _mixed_opacity(entity) -> list[str]:
    """Primitive kinds of ``entity`` that mix opaque and translucent colours: the viewer draws such a kind
    all translucent, sorted against lines by distance (what hid the path until it came near, issue 35)."""
    mixed = []
    for kind in ("cubes", "spheres", "cylinders", "arrows", "lines", "triangles", "models"):
        alphas = {p.color.a == 1.0 for p in getattr(entity, kind) if p.HasField("color")}
        if len(alphas) > 1:
            mixed.append(kind)
    return mixed


def test_no_entity_mixes_opaque_and_translucent_primitives_of_a_kind(recorded):
    topics = ["/arena", *[f"/env/w0/{env}/scene" for env in range(ENVS)]]
    seen = 0
    for topic, _m, upd in _decoded(recorded.files[0], topics):
        for entity in upd.entities:
            assert not _mixed_opacity(entity), (topic, entity.id, _mixed_opacity(entity))
            seen += 1
    assert seen > ENVS * 3  # arena, floor, robot, target and path entities were all looked at


def test_the_opacity_check_sees_a_mixed_entity(tmp_path):
    """Through a real MCAP file: an entity of an opaque and a translucent cube is found, the arena's are not."""
    from foxglove.channels import SceneUpdateChannel
    from foxglove.messages import Color, CubePrimitive, SceneEntity, SceneUpdate

    import foxglove
    from vlnav.services.recorder.scene import arena_entities

    path = tmp_path / "mixed.mcap"
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(str(path), context=ctx)
    mixed = SceneEntity(id="mixed", cubes=[CubePrimitive(color=Color(a=1.0)), CubePrimitive(color=Color(a=0.6))])
    SceneUpdateChannel("/arena", context=ctx).log(
        SceneUpdate(entities=[mixed, *arena_entities(get_profile("paper"), "w0/0", None)])
    )
    writer.close()
    found = {e.id: _mixed_opacity(e) for _t, _m, upd in _decoded(path, ["/arena"]) for e in upd.entities}
    assert found == {"mixed": ["cubes"], "w0/0/floor": [], "w0/0/arena": []}


def test_actions_instructions_and_episodes_are_json(recorded):
    path = recorded.files[0]
    with open(path, "rb") as f:
        reader = make_reader(f)
        counts = collections.Counter()
        for _s, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                body = json.loads(message.data)
                if "/action/" in channel.topic:
                    assert -1.0 <= body["left"] <= 1.0 and -1.0 <= body["right"] <= 1.0
                counts[channel.topic.split("/")[-1] if "/action/" not in channel.topic else "action"] += 1
                if channel.topic == "/episodes":
                    assert body["event"] in ("start", "end")
    assert counts["action"] == STEPS * ENVS
    assert counts["episodes"] == recorded.published["counts"]["episode"]
    assert counts["instruction"] >= ENVS


def test_dataset_joins_embeddings_with_expert_actions_and_filters_by_outcome(recorded):
    from vlnav.common import dataset

    d = dataset.load(recorded.files)
    assert len(d) == STEPS * ENVS and d.emb.shape == (STEPS * ENVS, 64) and d.model == "synthetic"
    assert d.stats["joined_batches"] == STEPS and d.stats["duplicates"] == 0
    # Rows come back with the ids they were published with: (seq, env_id) is unique.
    assert len(set(zip(d.seqs.tolist(), d.env_ids.tolist(), strict=True))) == len(d)
    outcomes = dataset.episode_outcomes(recorded.files)
    ok = dataset.load(recorded.files, outcomes=["success"])
    assert 0 < len(ok) < len(d)
    assert {outcomes[(RUN, int(e))] for e in ok.episodes} == {"success"}
    obs = list(dataset.iter_observations(recorded.files, outcomes=["timeout"]))
    assert obs and all(outcomes[(RUN, int(e))] == "timeout" for o in obs for e in o.episodes)
    assert all(o.images.shape[1:] == (IMAGE_PX, IMAGE_PX, 3) for o in obs)


def test_recorded_payloads_are_the_published_bytes(recorded):
    import hashlib

    from vlnav.common import dataset

    digests = [hashlib.sha256(r.payload).hexdigest() for r in dataset.iter_bus(recorded.files, ["obs"])]
    assert digests == recorded.published["obs_sha256"]


def test_learner_reads_recordings_through_the_dataset_reader(recorded):
    from vlnav.services.learner import load_training_data

    td = load_training_data(recorded.files)
    assert td.emb.shape == (STEPS * ENVS, 64) and td.actions.shape == (STEPS * ENVS, 2)


def test_layout_panels_point_at_recorded_topics(recorded):
    """foxglove/layout.json names the topics of worker sim0 (the sim's default id); the test run used w0."""
    layout = json.loads(LAYOUT.read_text())
    with open(recorded.files[0], "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    named = layout_topics("w0")
    assert named, "the layout names no topics"
    missing = {t for t in named - topics if "/action/student" not in t}  # no student in the test run
    assert not missing, missing
    panels = set(layout["configById"])

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert set(leaves(layout["layout"])) == panels
