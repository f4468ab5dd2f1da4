"""OPA policy core without a trained checkpoint: files, configs, data determinism, input checks, training smoke."""
from __future__ import annotations

import types

import numpy as np
import pytest
import torch

from opa_tasks.feedback import Perturbation
from opa_tasks.poses import Pose
from perception.scene_graph import ObjectNode, SceneGraph
from policies.opa import data as pdata
from policies.opa.adapt import adapt
from policies.opa.checkpoint_io import load_policy, read_checkpoint, save_policy
from policies.opa.model import OPAPolicy, PolicyConfig
from policies.opa.train import TrainConfig, train


def _graph():
    return SceneGraph(nodes=(ObjectNode(0, "cup", Pose(np.array([0.3, 0.0, 0.0]), [1, 0, 0, 0]), 0.1),))


def test_save_load_roundtrip_gives_identical_outputs(tmp_path):
    pol = OPAPolicy(PolicyConfig(dim=3), seed=3)
    f = save_policy(pol, tmp_path / "p.pt", {"dim": 3}, {"x": 1.0})
    back = load_policy(f)
    x = torch.randn(5, 3)
    nodes = torch.randn(5, 4, 3) * 3
    r = torch.rand(5, 4) + 0.5
    c = torch.randn(5, 4, 1)
    v1, a1 = pol.position_action(x, nodes, r, c, nodes[:, -1])
    v2, a2 = back.position_action(x, nodes, r, c, nodes[:, -1])
    assert torch.equal(v1, v2) and torch.equal(a1, a2)


def test_frozen_relation_network_is_the_trained_one_and_follows_every_weight_update():
    """Acting and adapting run f1 and f2 as one fused MLP; it must be the same function as the
    two MLPs training differentiates, before and after an optimiser step changes the weights."""
    pol = OPAPolicy(PolicyConfig(dim=3, layers=2), seed=5)
    net = pol.rot_net
    with torch.no_grad():  # the last attention layer starts at 0: give it weights to compare
        net.attn[-1].weight.normal_()
    x = torch.randn(4, 6, net.edge[0].in_features)
    mask = torch.rand(4, 6) > 0.2
    opt = torch.optim.Adam(net.parameters(), lr=0.1)
    for _ in range(2):
        e_t, a_t = net(x, mask)  # trainable: the two MLPs
        with torch.no_grad():
            e_f, a_f = net(x, mask)  # frozen: fused
        assert torch.allclose(e_f, e_t, rtol=1e-5, atol=1e-5) and torch.allclose(a_f, a_t, rtol=1e-5, atol=1e-6)
        (e_t.square().mean() + a_t[..., 0].mean()).backward()
        opt.step()
        opt.zero_grad()
    for p in net.parameters():  # adaptation: weights frozen, gradients through the input only
        p.requires_grad_(False)
    xg = x.clone().requires_grad_(True)
    e, a = net(xg, mask)
    (e.sum() + a[..., 0].sum()).backward()
    assert xg.grad is not None and torch.isfinite(xg.grad).all() and xg.grad.abs().sum() > 0


def test_frozen_network_follows_loaded_weights_and_dtype_after_acting():
    """The frozen path lists its weights once: loading other weights or converting the dtype after it
    has acted must still give the function of the weights now held, not of the first ones."""
    pol, other = OPAPolicy(PolicyConfig(dim=3), seed=5), OPAPolicy(PolicyConfig(dim=3), seed=6)
    for p in (pol, other):
        with torch.no_grad():
            p.pos_net.attn[-1].weight.normal_()
    x = torch.randn(3, 5, pol.pos_net.edge[0].in_features)
    with torch.no_grad():
        before = pol.pos_net(x, None)
        pol.load_state_dict(other.state_dict())
        after, want = pol.pos_net(x, None), other.pos_net(x, None)
        assert not torch.allclose(before[0], after[0])
        assert torch.equal(after[0], want[0]) and torch.equal(after[1], want[1])
        pol.double()
        e, a = pol.pos_net(x.double(), None)
    assert e.dtype == torch.float64 and torch.allclose(e.float(), want[0], atol=1e-5) and torch.allclose(a.float(), want[1], atol=1e-6)


def test_quaternion_matrices_match_scipy():
    from scipy.spatial.transform import Rotation

    from policies.geometry import quat_wxyz_to_matrix

    q = torch.randn(50, 4, dtype=torch.float64)
    ref = Rotation.from_quat(q.numpy()[:, [1, 2, 3, 0]]).as_matrix()  # scipy is xyzw
    assert np.abs(quat_wxyz_to_matrix(q).numpy() - ref).max() < 1e-6


def test_config_that_does_not_match_weights_is_rejected_naming_the_field(tmp_path):
    pol = OPAPolicy(PolicyConfig(dim=3))
    f = save_policy(pol, tmp_path / "p.pt", {}, {})
    blob = read_checkpoint(f)
    blob["policy_config"]["dim"] = 2
    torch.save(blob, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=r"'dim' is 2 .* dim=3"):
        load_policy(tmp_path / "bad.pt")
    blob["policy_config"]["dim"] = 3
    blob["policy_config"]["pos_feat_dim"] = 4
    torch.save(blob, tmp_path / "bad2.pt")
    with pytest.raises(ValueError, match=r"pos_feat_dim' is 4 .* pos_feat_dim=1"):
        load_policy(tmp_path / "bad2.pt")
    with pytest.raises(ValueError, match="rot_feat_dim"):
        save_policy(pol, tmp_path / "c.pt", {"rot_feat_dim": 2}, {})


def test_data_are_deterministic_per_seed_and_independent_of_workers(tmp_path):
    pdata.generate(3, "pos", 6, 5, tmp_path / "a", workers=1, progress=False)
    pdata.generate(3, "pos", 6, 5, tmp_path / "b", workers=2, progress=False)
    pdata.generate(3, "pos", 6, 6, tmp_path / "c", workers=1, progress=False)
    a, b, c = (pdata.load(tmp_path / k, "train") for k in "abc")
    for k in ("agent", "label", "nodes_p", "node_type"):
        assert np.array_equal(a[k], b[k])
    assert a["agent"].shape != c["agent"].shape or not np.array_equal(a["agent"], c["agent"])
    np.testing.assert_allclose(np.linalg.norm(a["label"], axis=1), 1.0, atol=1e-5)


def test_rotation_data_mark_care_steps_and_balance_needs_them(tmp_path):
    meta = pdata.generate(2, "rot", 20, 2, tmp_path / "r", workers=1, progress=False)
    d = pdata.load(tmp_path / "r", "train")
    care_obj = d["node_type"][:, 0] == 1
    assert d["changing"].any() and not d["changing"][~care_obj].any()
    assert 0 < meta["changing_fraction_train"] < 1


def test_bad_data_arguments_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="--dim"):
        pdata.generate(4, "pos", 10, 0, tmp_path)
    with pytest.raises(ValueError, match="--kind"):
        pdata.generate(3, "vel", 10, 0, tmp_path)
    with pytest.raises(FileNotFoundError, match="opa data generate"):
        pdata.load(tmp_path / "missing", "train")


def test_training_smoke_and_resume(tmp_path):
    for kind in ("pos", "rot"):
        pdata.generate(2, kind, 12, 1, tmp_path / kind, workers=1, progress=False)
    cfg = TrainConfig(dim=2, pos_data=str(tmp_path / "pos"), rot_data=str(tmp_path / "rot"), pos_epochs=1, rot_epochs=1,
                      batch_size=32)
    m1 = train(cfg, tmp_path / "a.pt", progress=False, log=lambda s: None)
    assert np.isfinite(m1["pos_test_loss"]) and np.isfinite(m1["rot_test_loss"])
    cfg2 = TrainConfig(**{**cfg.to_dict(), "rot_epochs": 2})
    m2 = train(cfg2, tmp_path / "b.pt", resume=tmp_path / "a.pt", progress=False, log=lambda s: None)
    # the resumed run keeps the first run's history and adds one rotation epoch
    assert [h["epoch"] for h in m2["history"]["rot"]] == [1, 2]
    assert m2["history"]["pos"] == m1["history"]["pos"]
    assert 0.0 <= read_checkpoint(tmp_path / "b.pt")["metrics"]["ignore_calibration"]["lambda_p"] <= 1.0


def test_perturbation_in_carried_frame_is_the_tcp_poses_times_the_carried_offset():
    off = Pose(np.array([0.0, 0.0, 0.1]), [0.0, 1.0, 0.0, 0.0])
    tcp = (Pose(np.array([0.3, 0.0, 0.2]), [1, 0, 0, 0]), Pose(np.array([0.4, 0.1, 0.2]), [0.0, 0.0, 0.0, 1.0]))
    pert = Perturbation(poses=tcp, start_step=3, end_step=9, noise={"sigma": 0.01}, carried_offset=off, task="t")
    c = pert.in_carried_frame()
    assert np.allclose(c.poses[0].p, [0.3, 0.0, 0.3]) and np.allclose(c.poses[1].p, [0.4, 0.1, 0.3])
    for a, b in zip(c.poses, tcp):
        assert np.allclose((b * off).p, a.p) and np.allclose((b * off).q, a.q)
    assert (c.start_step, c.end_step, c.noise, c.task, c.carried_offset) == (3, 9, {"sigma": 0.01}, "t", off)
    assert c.noise is not pert.noise and pert.poses == tcp


def test_perturbation_with_fewer_than_two_poses_or_nan_is_rejected():
    pol = OPAPolicy(PolicyConfig(dim=3))
    p = Pose(np.zeros(3), [1, 0, 0, 0])
    with pytest.raises(ValueError, match="at least two poses"):
        Perturbation(poses=(p,), start_step=0, end_step=0)
    with pytest.raises(ValueError, match="at least two poses"):
        adapt(pol, _graph(), types.SimpleNamespace(poses=(p,)), start=p, goal=p)
    bad = Pose(np.ones(3), [1, 0, 0, 0])
    object.__setattr__(bad, "p", np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="NaN"):
        adapt(pol, _graph(), types.SimpleNamespace(poses=(p, bad)), start=p, goal=p)
    with pytest.raises(ValueError, match="NaN"):
        Perturbation.from_arrays(np.array([[0, 0, 0], [np.nan, 0, 0]]), np.array([[1, 0, 0, 0]] * 2), start_step=0, end_step=1)


def test_long_range_kinds_pull_to_their_shell_from_outside_the_reach():
    """The pre-training expert: an object 2 reaches off the line shapes the path only if it is of a
    long-range kind (strong attract / far attract: to 0.25 / 0.9 of its reach); attract, repel and
    none act inside one reach only; and every kind is in the position data with its own type id."""
    from policies.opa import synthetic as syn

    s, g = np.zeros(3), np.array([8.0, 0.0, 0.0])
    radius = 3.0
    reach = radius + syn.DEFAULT_AGENT_RADIUS
    o = np.array([4.0, 2.0 * reach, 0.0])
    closest = {}
    for kind in ("attract", "repel", "none", "strong_attract", "far_attract"):
        path = syn.elastic_band(s, g, [syn.BandObject(o, radius, kind)], shells=True)
        closest[kind] = float(np.min(np.linalg.norm(path - o, axis=1)) / reach)
    for kind in ("attract", "repel", "none"):
        assert closest[kind] == pytest.approx(2.0, abs=0.02), closest
    assert closest["strong_attract"] == pytest.approx(syn.ATTRACT_SHELL["strong_attract"], abs=0.05), closest
    assert closest["far_attract"] == pytest.approx(syn.ATTRACT_SHELL["far_attract"], abs=0.05), closest
    types = {int(t) for i in range(40) for t in pdata.position_trajectory(3, 1, i)["node_type"][0]}
    assert types == {0, 1, 2, 3, 4, 5}


def test_blended_long_range_objects_pull_to_a_shell_between_the_two():
    """Pre-training's continuum: a long-range object with a shell between strong and far attract's
    passes at that shell (monotone in the blend), and the data label it as that blend of the two
    types (node_type strong, node_mix_type far, node_mix the fraction), every other node unblended."""
    from policies.opa import synthetic as syn

    s, g = np.zeros(3), np.array([8.0, 0.0, 0.0])
    radius = 3.0
    reach = radius + syn.DEFAULT_AGENT_RADIUS
    o = np.array([4.0, 2.0 * reach, 0.0])
    near, far = (syn.ATTRACT_SHELL[k] for k in syn.LONG_RANGE_KINDS)
    closest = []
    for m in (0.0, 0.5, 1.0):
        obj = syn.BandObject(o, radius, "strong_attract", near + m * (far - near))
        path = syn.elastic_band(s, g, [obj], shells=True)
        closest.append(float(np.min(np.linalg.norm(path - o, axis=1)) / reach))
    assert closest[0] < closest[1] < closest[2], closest
    assert closest[1] == pytest.approx(near + 0.5 * (far - near), abs=0.05), closest
    blended = unblended = 0
    for i in range(60):
        t = pdata.position_trajectory(3, 1, i)
        typ, mix_typ, mix = t["node_type"][0], t["node_mix_type"][0], t["node_mix"][0]
        for a, b, w in zip(typ, mix_typ, mix):
            if w > 0:
                blended += 1
                assert (a, b) == (pdata.POS_TYPE_ID["strong_attract"], pdata.POS_TYPE_ID["far_attract"]) and w <= 1
            else:
                unblended += 1
                assert a == b
    assert blended > 5 and unblended > 5, (blended, unblended)


def test_far_care_turns_from_farther_out_and_blends_interpolate_the_reach():
    """The rotation expert's care weight: care turns inside CARE_FULL and not beyond CARE_ZERO, far
    care the same from farther out, a blend in between; the rotation data label care objects as that
    blend (node_type care, node_mix_type far care, node_mix the fraction), ignore objects unblended."""
    from policies.opa import synthetic as syn

    srd = np.array([1.0, 1.5, 1.9, 2.6])
    assert syn.care_weight(srd).tolist() == [1.0, 0.0, 0.0, 0.0]
    assert syn.care_weight(srd, 1.0).tolist() == [1.0, 1.0, 1.0, 0.0]
    half = syn.care_weight(srd, 0.5)
    assert half[0] == 1.0 and 0.0 < half[2] < 1.0 and half[3] == 0.0
    assert half[1] == pytest.approx(1.0)  # the blend's full reach is 1.55
    ids = pdata.ROT_TYPE_ID
    seen = {"care": 0, "far": 0, "blend": 0, "ignore": 0}
    for i in range(60):
        t = pdata.rotation_trajectory(3, 2, i)
        typ, mix_typ, mix = t["node_type"][0], t["node_mix_type"][0], t["node_mix"][0]
        assert (typ[1:] == mix_typ[1:]).all() and (mix[1:] == 0).all()  # start and goal are never blended
        if typ[0] == ids["ignore"]:
            assert mix_typ[0] == ids["ignore"] and mix[0] == 0 and not t["changing"].any()
            seen["ignore"] += 1
        else:
            assert (typ[0], mix_typ[0]) == (ids["care"], ids["far_care"]) and 0 <= mix[0] <= 1
            seen["care" if mix[0] == 0 else "far" if mix[0] == 1 else "blend"] += 1
    assert min(seen.values()) >= 5, seen
