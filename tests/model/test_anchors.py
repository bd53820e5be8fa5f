"""Anchor nodes (model.anchor=retrieval): candidates, bank, retrieval inside the model, padding, scripting."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from helpers import random_batch

from transcamp.anchors import anchor_candidates
from transcamp.errors import TransCampError
from transcamp.model import ModelConfig, build_model
from transcamp.model.retrieval import RetrievalLocalizer
from transcamp.poses import quat_to_matrix

C = 24


def anchored(bank: int = 12, seed: int = 0, **kw):
    torch.manual_seed(seed)
    model = build_model("transcamp", backbone="none", feature_dim=C, hidden_dim=32, heads=4, anchor="retrieval",
                        **kw).eval()
    g = torch.Generator().manual_seed(seed + 100)
    q = torch.nn.functional.normalize(torch.randn(bank, 4, generator=g), dim=-1)
    model.set_anchors(torch.randn(bank, C, generator=g), q, torch.randn(bank, 3, generator=g))
    return model


def frames(seqs):
    return [SimpleNamespace(sequence=s, index=i, name=f"{s}/{i}") for s, n in seqs for i in range(n)]


def test_candidates_leave_out_the_frame_and_its_walk_neighbours():
    fr = frames([("a", 10), ("b", 10)])
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(20, 8))
    got = anchor_candidates(fr, desc, topk=3, exclude=2)
    unit = desc / np.linalg.norm(desc, axis=1, keepdims=True)
    sim = unit @ unit.T
    for i in range(20):
        allowed = [j for j in range(20) if not (fr[j].sequence == fr[i].sequence and abs(j - i) <= 2)]
        expect = sorted(allowed, key=lambda j: -sim[i, j])[:3]
        assert got[i].tolist() == expect
    # exclude=0 leaves out only the frame itself; identical neighbours are then the first choice
    twin = np.repeat(desc[:5], 2, axis=0)
    fr2 = frames([("a", 10)])
    first = anchor_candidates(fr2, twin, topk=1, exclude=0)[:, 0]
    assert first.tolist() == [1, 0, 3, 2, 5, 4, 7, 6, 9, 8]


def test_candidates_repeat_when_few_remain_and_fail_when_none():
    fr = frames([("a", 3), ("b", 1)])
    desc = np.eye(4) + 0.1
    got = anchor_candidates(fr, desc, topk=3, exclude=5)
    assert got.tolist() == [[3, 3, 3]] * 3 + [[0, 1, 2]]   # walk a: only b is left, repeated
    alone = anchor_candidates(frames([("a", 4)]), desc, topk=2, exclude=5)   # one short walk: only itself out
    assert all(i not in row for i, row in enumerate(alone.tolist())) and alone.shape == (4, 2)
    with pytest.raises(TransCampError, match="at least two training frames"):
        anchor_candidates(frames([("a", 1)]), desc[:1], topk=1, exclude=0)
    for kw in ({"topk": 0, "exclude": 1}, {"topk": 2, "exclude": -1}, {"topk": True, "exclude": 1}):
        with pytest.raises(TransCampError, match="anchor_"):
            anchor_candidates(fr, desc, **kw)
    with pytest.raises(TransCampError, match="one descriptor per frame"):
        anchor_candidates(fr, desc[:3], topk=1, exclude=0)


@pytest.mark.parametrize("frame", ["world", "camera"])
def test_untrained_correction_gives_the_retrieved_pose(frame):
    """With the pose head's last layer at zero an anchored model returns exactly the pose of the
    training frame that the retrieval baseline picks (an independent nearest-neighbour search)."""
    model = anchored(anchor_frame=frame)
    torch.nn.init.zeros_(model.abs_head.mlp[2].weight)
    torch.nn.init.zeros_(model.abs_head.mlp[2].bias)
    batch = random_batch(sizes=(5, 3), seed=4)
    batch["features"][1, :3] = model.anchor_feat[[7, 2, 7]] * 2.0 + 1e-3   # scaled copies of bank entries
    out = model(batch)
    bank_q, bank_t = model.anchor_pose[:, :4], model.anchor_pose[:, 4:]
    ref = RetrievalLocalizer(model.anchor_feat, bank_q, bank_t)(batch)
    assert ref["retrieved"][1, :3].tolist() == [7, 2, 7]
    mask = batch["node_mask"]
    assert torch.allclose(out["q"][mask], ref["q"][mask], atol=1e-6)
    assert torch.allclose(out["t"][mask], ref["t_world"][mask], atol=1e-6)
    assert torch.equal(out["t"][~mask], torch.zeros_like(out["t"][~mask]))   # padding: identity pose


def test_camera_frame_correction_moves_along_the_anchor_camera_axes():
    """``anchor_frame=camera``: a constant head output (dq, dt) gives R = R_a dR and t = t_a + R_a dt."""
    model = anchored(anchor_frame="camera")
    last = model.abs_head.mlp[2]
    torch.nn.init.zeros_(last.weight)
    dq = torch.nn.functional.normalize(torch.tensor([1.0, 0.1, -0.05, 0.2]), dim=0)
    dt = torch.tensor([0.3, -0.2, 0.5])
    with torch.no_grad():
        last.bias.copy_(torch.cat((dq - torch.tensor([1.0, 0, 0, 0]), dt)))
    batch = random_batch(sizes=(4, 2), seed=6)
    out = model(batch)
    idx = model.nearest_anchors(batch["features"])[..., 0]
    qa, ta = model.anchor_pose[idx, :4], model.anchor_pose[idx, 4:]
    Ra = quat_to_matrix(qa)
    mask = batch["node_mask"]
    want_R = (Ra @ quat_to_matrix(dq))[mask]
    assert torch.allclose(quat_to_matrix(out["q"])[mask], want_R, atol=1e-5)
    assert torch.allclose(out["t"][mask], (ta + (Ra @ dt.unsqueeze(-1)).squeeze(-1))[mask], atol=1e-5)
    world = anchored(anchor_frame="world")   # the other frame adds the same output in world axes
    world.load_state_dict(model.state_dict())
    assert not torch.allclose(world(batch)["t"][mask], out["t"][mask], atol=1e-3)
    with pytest.raises(TransCampError, match="anchor_frame"):
        ModelConfig(backbone="none", feature_dim=C, anchor="retrieval", anchor_frame="anchor")


@pytest.mark.parametrize("frame", ["camera", "world"])
def test_correction_is_shrunk_at_prediction_only(frame):
    """``model.correction_scale``: with a constant head output, the translation at scale s is the
    start plus s times the full correction; 0 is the start alone (the head's last layer zeroed).
    ``model.correction_threshold`` τ: the factor is ``1 − τ/|dt|`` below the shift's size, 0 above.
    Training ignores both, so the loss still sees the whole correction."""
    model = anchored(anchor_frame=frame)
    torch.nn.init.zeros_(model.abs_head.mlp[2].weight)   # every node's correction is the bias
    with torch.no_grad():
        model.abs_head.mlp[2].bias.copy_(torch.tensor([0.0, 0.05, -0.02, 0.1, 0.3, -0.2, 0.5]))
    batch = random_batch(sizes=(4, 2), seed=6)
    mask = batch["node_mask"]
    full = model(batch)
    model.correction_scale = 0.0
    start = model(batch)
    model.correction_scale = 0.5
    half = model(batch)
    want = 0.5 * (start["t"] + full["t"])
    assert torch.allclose(half["t"][mask], want[mask], atol=1e-5)
    assert not torch.allclose(half["t"][mask], full["t"][mask], atol=1e-3)
    shift = float(torch.tensor([0.3, -0.2, 0.5]).norm())
    model.correction_scale, model.correction_threshold = 1.0, 0.25 * shift
    assert torch.allclose(model(batch)["t"][mask], (start["t"] + 0.75 * (full["t"] - start["t"]))[mask], atol=1e-5)
    model.correction_threshold = 1.01 * shift
    assert torch.allclose(model(batch)["t"][mask], start["t"][mask], atol=1e-6)
    model.correction_threshold = 0.0
    zeroed = anchored(anchor_frame=frame)
    torch.nn.init.zeros_(zeroed.abs_head.mlp[2].weight)
    torch.nn.init.zeros_(zeroed.abs_head.mlp[2].bias)
    assert torch.allclose(start["q"][mask], zeroed(batch)["q"][mask], atol=1e-6)
    assert torch.allclose(start["t"][mask], zeroed(batch)["t"][mask], atol=1e-6)
    model.train()   # (no dropout: model.dropout is 0)
    assert torch.allclose(model(batch)["t"][mask], full["t"][mask], atol=1e-5)
    for bad in (-0.1, 1.5):
        with pytest.raises(TransCampError, match="correction_scale"):
            ModelConfig(backbone="none", feature_dim=C, anchor="retrieval", correction_scale=bad)
    with pytest.raises(TransCampError, match="correction_threshold"):
        ModelConfig(backbone="none", feature_dim=C, anchor="retrieval", correction_threshold=-1.0)


@pytest.mark.parametrize("frame", ["camera", "world"])
def test_regressed_centre_keeps_the_anchor_rotation_only(frame):
    """``model.anchor_translation=regressed``: a constant head output (dq, t) gives the anchor's
    rotation corrected by dq and the centre t itself, whatever the anchor's centre; the scale
    shrinks the rotation's correction only, and a threshold on the start's shift is refused."""
    model = anchored(anchor_frame=frame, anchor_translation="regressed")
    last = model.abs_head.mlp[2]
    torch.nn.init.zeros_(last.weight)
    dq = torch.tensor([0.0, 0.05, -0.02, 0.1])
    t = torch.tensor([0.3, -0.2, 0.5])
    with torch.no_grad():
        last.bias.copy_(torch.cat((dq, t)))
    batch = random_batch(sizes=(4, 2), seed=6)
    mask = batch["node_mask"]
    out = model(batch)
    assert torch.allclose(out["t"][mask], t.expand(int(mask.sum()), 3), atol=1e-6)
    start = anchored(anchor_frame=frame)   # the same weights, the centre a correction of the start
    start.load_state_dict(model.state_dict())
    assert torch.allclose(start(batch)["q"][mask], out["q"][mask], atol=1e-6)
    assert not torch.allclose(start(batch)["t"][mask], out["t"][mask], atol=1e-2)
    model.correction_scale = 0.0
    alone = model(batch)
    assert torch.allclose(alone["t"][mask], out["t"][mask], atol=1e-6)
    idx = model.nearest_anchors(batch["features"])[..., 0]
    assert torch.allclose(alone["q"][mask], model.anchor_pose[idx, :4][mask], atol=1e-6)
    model.train()
    (model(batch)["t"].square().sum()).backward()
    assert last.weight.grad is not None and last.weight.grad[4:].abs().sum() > 0
    with pytest.raises(TransCampError, match="anchor_translation"):
        ModelConfig(backbone="none", feature_dim=C, anchor="retrieval", anchor_translation="anchor")
    with pytest.raises(TransCampError, match="correction_threshold needs"):
        ModelConfig(backbone="none", feature_dim=C, anchor="retrieval", anchor_translation="regressed",
                    correction_threshold=0.1)


def test_votes_average_the_passes_of_the_nearest_anchors():
    model = anchored(bank=10)
    batch = random_batch(sizes=(5, 3), seed=7)
    ranked = model.nearest_anchors(batch["features"], 3)
    passes = [model(dict(batch, anchor_index=ranked[..., k])) for k in range(3)]
    model.anchor_votes = 3
    out = model(batch)
    assert torch.allclose(out["t"], sum(o["t"] for o in passes) / 3, atol=1e-6)
    assert torch.allclose(out["q"].norm(dim=-1), torch.ones(out["q"].shape[:-1]), atol=1e-6)
    with pytest.raises(TransCampError, match="anchor_votes"):
        ModelConfig(backbone="none", feature_dim=C, anchor="retrieval", anchor_votes=0)


def test_training_index_replaces_retrieval_and_changes_the_prediction():
    model = anchored()
    batch = random_batch(sizes=(5, 3), seed=5)
    own = model.nearest_anchors(batch["features"])[..., 0]
    other = (own + 1) % model.anchor_feat.shape[0]
    a = model(batch)
    assert torch.allclose(model(dict(batch, anchor_index=own))["t"], a["t"], atol=1e-6)
    assert not torch.allclose(model(dict(batch, anchor_index=other))["t"], a["t"], atol=1e-3)
    with pytest.raises(TransCampError, match="anchor_index has shape"):
        model(dict(batch, anchor_index=own[:, :2]))


def test_padding_is_inert_and_gradients_reach_every_parameter():
    model = anchored(bank=9)
    batch = random_batch(sizes=(4, 7), N=7, seed=1)
    padded = model(batch)
    alone = {k: v[:1, :4] if k in ("features", "node_mask", "order", "q_gt", "t_gt") else v[:1, :4, :4]
             for k, v in batch.items()}
    single = model(alone)
    assert torch.allclose(padded["t"][0, :4], single["t"][0], atol=1e-5)
    assert torch.allclose(padded["q"][0, :4], single["q"][0], atol=1e-5)
    model.train()
    out = model(batch)
    (out["t"].square().sum() + out["q"].sum() + out["edge_t"].square().sum()).backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.abs().sum())]
    assert not missing
    assert "anchor_feat" not in dict(model.named_parameters())


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_bank_is_saved_with_the_weights_and_scripted():
    model = anchored(bank=11)
    batch = random_batch(seed=2)
    fresh = build_model("transcamp", backbone="none", feature_dim=C, hidden_dim=32, heads=4,
                        anchor="retrieval").eval()
    with pytest.raises(TransCampError, match="empty anchor bank"):
        fresh(batch)
    fresh.load_state_dict(model.state_dict())
    assert fresh.anchor_feat.shape == (11, C)
    assert torch.allclose(fresh(batch)["t"], model(batch)["t"])
    scripted = torch.jit.script(model)
    assert torch.allclose(scripted(batch)["t"], model(batch)["t"], atol=1e-6)
    plain = build_model("transcamp", backbone="none", feature_dim=C, hidden_dim=32, heads=4)
    assert not any(k.startswith("anchor_") for k in plain.state_dict())   # old checkpoints still load


def test_bank_and_config_are_checked():
    model = anchored()
    with pytest.raises(TransCampError, match="set_anchors: expected"):
        model.set_anchors(torch.zeros(3, C + 1), torch.zeros(3, 4), torch.zeros(3, 3))
    with pytest.raises(TransCampError, match="NaN"):
        model.set_anchors(torch.full((3, C), float("nan")), torch.ones(3, 4), torch.zeros(3, 3))
    with pytest.raises(TransCampError, match="without model.anchor"):
        build_model("transcamp", backbone="none", feature_dim=C, hidden_dim=32).set_anchors(
            torch.zeros(3, C), torch.ones(3, 4), torch.zeros(3, 3))
    with pytest.raises(TransCampError, match="unknown anchor"):
        ModelConfig(backbone="none", feature_dim=C, anchor="nearest")
    posenet = build_model("posenet", backbone="none", feature_dim=C, hidden_dim=32, anchor="retrieval")
    assert not posenet.anchored   # a config's anchors do not apply to PoseNet, as its graph layers do not
    with pytest.raises(TransCampError, match="needs cached features"):
        ModelConfig(anchor="retrieval")   # with its own (fine-tuned) backbone


def test_geometry_turns_the_anchor_rotation_and_is_required():
    """``anchor_geometry``: with the head's last layer at zero the pose is (R_a R_rel, t_a); the
    geometry's direction and score are inputs; a batch without it is refused."""
    model = anchored(anchor_frame="camera", anchor_geometry=True)
    torch.nn.init.zeros_(model.abs_head.mlp[2].weight)
    torch.nn.init.zeros_(model.abs_head.mlp[2].bias)
    batch = random_batch(sizes=(4, 2), seed=8)
    with pytest.raises(TransCampError, match="two-view geometry of its anchors"):
        model(batch)
    idx = torch.tensor([[3, 1, 4, 1], [5, 9, 0, 0]])
    g = torch.Generator().manual_seed(1)
    q_rel = torch.nn.functional.normalize(torch.tensor([1.0, 0.0, 0.0, 0.0]) + 0.2 * torch.randn(2, 4, 4, generator=g),
                                          dim=-1)
    direction = torch.nn.functional.normalize(torch.randn(2, 4, 3, generator=g), dim=-1)
    geom = torch.cat((q_rel, direction, torch.full((2, 4, 1), 0.5)), -1)
    out = model(dict(batch, anchor_index=idx, anchor_geom=geom))
    mask = batch["node_mask"]
    want = quat_to_matrix(model.anchor_pose[idx, :4]) @ quat_to_matrix(q_rel)
    assert torch.allclose(quat_to_matrix(out["q"])[mask], want[mask], atol=1e-5)
    assert torch.allclose(out["t"][mask], model.anchor_pose[idx, 4:][mask], atol=1e-6)
    with pytest.raises(TransCampError, match="anchor_geom must be"):
        model(dict(batch, anchor_index=idx, anchor_geom=geom[..., :7]))
    with pytest.raises(TransCampError, match="needs model.anchor"):
        ModelConfig(backbone="none", feature_dim=C, anchor_geometry=True)


def test_direction_and_score_reach_the_prediction():
    model = anchored(anchor_frame="camera", anchor_geometry=True)
    batch = random_batch(sizes=(3,), seed=9)
    idx = torch.tensor([[0, 1, 2]])
    base = torch.tensor([1.0, 0, 0, 0, 0, 0, 1, 0.5]).expand(1, 3, 8).clone()
    other = base.clone()
    other[..., 4:7] = torch.tensor([1.0, 0, 0])
    a = model(dict(batch, anchor_index=idx, anchor_geom=base))["t"]
    b = model(dict(batch, anchor_index=idx, anchor_geom=other))["t"]
    assert not torch.allclose(a, b, atol=1e-6)


def test_pair_geometry_reads_the_cached_two_view_pose(synth_scene, tmp_path):
    from transcamp.anchors import NO_GEOMETRY, pair_geometry, query_anchors
    from transcamp.config import load_config
    from transcamp.datasets import load_dataset
    from transcamp.graph.prepare import prepare_graph_cache

    ds = load_dataset("7scenes", synth_scene)
    train = ds.split("train")
    cfg = load_config("synth", [f"data.root={synth_scene}", "graph.max_keypoints=256"])
    a, b, far = train[0].name, train[2].name, train[30].name
    cache = prepare_graph_cache(train[:3], tmp_path, cfg["graph"], progress=False, pairs=[(a, b)], summary=False)
    geom = pair_geometry(cache, [(a, b), (b, a), (a, far)])
    m = cache.match(a, b)
    assert m is not None and m.rel_init is not None
    np.testing.assert_allclose(geom[0, :7], m.rel_init, atol=1e-6)
    assert geom[0, 7] == pytest.approx(m.score)
    np.testing.assert_allclose(geom[1, :7], cache.match(b, a).rel_init, atol=1e-6)   # the other direction
    np.testing.assert_array_equal(geom[2], NO_GEOMETRY)                               # never matched
    model = anchored(bank=5)
    assert query_anchors(model, train[:2], torch.zeros(2, C), None, tmp_path, cfg["graph"]) is None  # retrieves itself
    geo = anchored(bank=5, anchor_geometry=True)
    with pytest.raises(TransCampError, match="expected its 5 training frames, got 3"):
        query_anchors(geo, train[:2], torch.zeros(2, C), train[:3], tmp_path, cfg["graph"])


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_triangulation_starts_the_centre_where_the_anchor_rays_meet():
    """``anchor_triangulate``: with the head's last layer at zero the centre is the point the rays
    from the anchors (each one's two-view direction turned by its rotation) meet at; a node whose
    rays are parallel keeps each pass's anchor centre; training takes one pass, the first anchor;
    with ``anchor_ray_sigma_deg`` a wrong ray does not move it."""
    model = anchored(bank=12, anchor_frame="camera", anchor_geometry=True, anchor_triangulate=3, anchor_votes=2)
    torch.nn.init.zeros_(model.abs_head.mlp[2].weight)
    torch.nn.init.zeros_(model.abs_head.mlp[2].bias)
    batch = random_batch(sizes=(4, 2), seed=8)
    g = torch.Generator().manual_seed(2)
    idx = torch.stack([torch.randperm(12, generator=g)[:3] for _ in range(8)]).reshape(2, 4, 3)
    target = torch.randn(2, 4, 3, generator=g)
    qa, ta = model.anchor_pose[idx, :4], model.anchor_pose[idx, 4:]
    world = target.unsqueeze(-2) - ta
    world[0, 0] = torch.tensor([0.0, 0.0, 1.0])                    # node (0, 0): three parallel rays
    direction = torch.nn.functional.normalize((quat_to_matrix(qa).transpose(-1, -2) @ world.unsqueeze(-1))
                                              .squeeze(-1), dim=-1)
    geom = torch.cat((torch.tensor([1.0, 0, 0, 0]).expand(2, 4, 3, 4), direction, torch.full((2, 4, 3, 1), 0.5)), -1)
    feed = dict(batch, anchor_index=idx, anchor_geom=geom)
    out = model(feed)
    mask = batch["node_mask"].clone()
    mask[0, 0] = False
    assert torch.allclose(out["t"][mask], target[mask], atol=1e-4)
    assert torch.allclose(out["t"][0, 0], ta[0, 0, :2].mean(0), atol=1e-5)   # two votes, each its own centre
    assert torch.allclose(torch.jit.script(model)(feed)["t"], out["t"], atol=1e-6)
    model.train()
    trained = model(feed)
    assert torch.allclose(trained["t"][mask], target[mask], atol=1e-4)
    assert torch.allclose(quat_to_matrix(trained["q"])[mask], quat_to_matrix(qa[..., 0, :])[mask], atol=1e-5)
    with pytest.raises(TransCampError, match="triangulates from 3 anchors"):
        model(dict(feed, anchor_index=idx[..., :2], anchor_geom=geom[..., :2, :]))
    for kw in ({"anchor_geometry": True, "anchor_triangulate": 1}, {"anchor_triangulate": 3}):
        with pytest.raises(TransCampError, match="anchor_triangulate"):
            ModelConfig(backbone="none", feature_dim=C, anchor="retrieval", **kw)
    # robust meeting point (anchor_ray_sigma_deg): the same on consistent rays; one wrong ray among
    # four moves the least-squares start, not the robust one; scripted alike
    robust = anchored(bank=12, anchor_frame="camera", anchor_geometry=True, anchor_triangulate=4, anchor_votes=1,
                      anchor_ray_sigma_deg=1.0)
    plain = anchored(bank=12, anchor_frame="camera", anchor_geometry=True, anchor_triangulate=4, anchor_votes=1)
    for m in (robust, plain):
        torch.nn.init.zeros_(m.abs_head.mlp[2].weight)
        torch.nn.init.zeros_(m.abs_head.mlp[2].bias)
    idx4 = torch.stack([torch.randperm(12, generator=g)[:4] for _ in range(8)]).reshape(2, 4, 4)
    qa, ta = robust.anchor_pose[idx4, :4], robust.anchor_pose[idx4, 4:]
    world = target.unsqueeze(-2) - ta
    world[..., 0, :] = torch.tensor([0.3, 1.0, 0.2])                 # the first anchor's ray is wrong
    direction = torch.nn.functional.normalize((quat_to_matrix(qa).transpose(-1, -2) @ world.unsqueeze(-1))
                                              .squeeze(-1), dim=-1)
    geom4 = torch.cat((torch.tensor([1.0, 0, 0, 0]).expand(2, 4, 4, 4), direction, torch.full((2, 4, 4, 1), 0.5)), -1)
    feed4 = dict(batch, anchor_index=idx4, anchor_geom=geom4)
    real = batch["node_mask"]
    out_r, out_p = robust(feed4), plain(feed4)
    err_r = (out_r["t"] - target).norm(dim=-1)[real]
    err_p = (out_p["t"] - target).norm(dim=-1)[real]
    assert err_r.median() < 0.05 < err_p.median()
    assert torch.allclose(torch.jit.script(robust)(feed4)["t"], out_r["t"], atol=1e-6)
    with pytest.raises(TransCampError, match="anchor_ray_sigma_deg"):
        ModelConfig(backbone="none", feature_dim=C, anchor="retrieval", anchor_ray_sigma_deg=-1.0)


def test_anchor_pairs_get_their_two_view_poses_whatever_graph_two_view_says(synth_scene, tmp_path):
    """The anchors' geometry is the pairs' two-view poses: with ``graph.two_view: false`` (the default
    of configs without it) they were never computed, and every start fell back to the raw anchor pose."""
    from transcamp.anchors import GEOMETRY_DIM, _match_pairs
    from transcamp.config import load_config
    from transcamp.datasets import load_section

    cfg = load_config("synth", [f"data.root={synth_scene}", "graph.two_view=false", "graph.max_keypoints=256",
                                "graph.long_side=256"])
    ds = load_section(cfg["data"] if isinstance(cfg["data"], dict) else cfg["data"][0])
    train = ds.split("train")[:6]
    index = np.array([[1, 2], [0, 2], [3, 4]])
    geometry = _match_pairs(train[:3], train, index, tmp_path, cfg["graph"], progress=False)
    assert geometry.shape == (3, 2, GEOMETRY_DIM)
    assert (np.abs(geometry[..., 4:7]).sum(-1) > 0.5).sum() >= 4, geometry
