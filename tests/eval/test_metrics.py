"""eval.metrics: hand-computed cases and a plain numpy version of the evaluation formulas (eval/metrics.py docstring)."""

import math

import numpy as np
import pytest
import torch

from eval import metrics as M

NB = 24


def run(sim, ref, steps, **kw):
    """sim, ref: (T, W, 24, 3) with frame 0 first; returns the per_clip dict."""
    sim = torch.as_tensor(np.asarray(sim), dtype=torch.float32)
    ref = torch.as_tensor(np.asarray(ref), dtype=torch.float32)
    kw.setdefault("pa_mpjpe", True)
    m = M.ImitationMetrics(sim.shape[1], torch.as_tensor(steps), "cpu", **kw)
    m.begin(sim[0], ref[0])
    for t in range(1, sim.shape[0]):
        m.update(sim[t], ref[t])
    return m.per_clip()


def walk(rng, T, W):
    """A smooth-ish random reference: (T, W, 24, 3)."""
    base = rng.normal(size=(1, W, NB, 3))
    return base + np.cumsum(rng.normal(scale=0.02, size=(T, W, NB, 3)), axis=0)


def mean_mm(pc, name):
    s, c = M.ERRORS[name]
    return 1000.0 * float(pc[s][0]) / int(pc[c][0])


def test_eval_mask_leaves_out_toes_and_hands():
    from warp_sim.envs import config
    from warp_sim.humanoid import BODY_NAMES

    mask = M.default_eval_body_mask()
    left_out = {BODY_NAMES[i] for i in range(len(BODY_NAMES)) if not bool(mask[i])}
    assert left_out == {"L_Toe", "R_Toe", "L_Hand", "R_Hand"}
    assert M.FAIL_DISTANCE == config.ImitationConfig().eval_distance


def test_constant_offset_after_start(rng):
    # 4 frames, frame 0 matched, then every body 10 cm off in x
    ref = walk(rng, 4, 1)
    sim = ref.copy()
    sim[1:, ..., 0] += 0.1
    pc = run(sim, ref, [3])
    assert mean_mm(pc, "e_g_mpjpe") == pytest.approx(100.0, abs=1e-3)
    assert mean_mm(pc, "e_mpjpe") == pytest.approx(0.0, abs=1e-3)
    assert mean_mm(pc, "e_pa_mpjpe") == pytest.approx(0.0, abs=1e-2)
    # frame 0 enters neither vel nor acc (the public code's rule): v_1, v_2 and a_2 are exact
    assert mean_mm(pc, "e_vel") == pytest.approx(0.0, abs=1e-3)
    assert mean_mm(pc, "e_acc") == pytest.approx(0.0, abs=1e-3)
    assert [int(pc[k][0]) for k in ("pos_count", "vel_count", "acc_count")] == [3, 2, 1]
    assert not bool(pc["failed"][0]) and int(pc["fail_step"][0]) == -1


def test_constant_offset_from_frame_zero_has_no_vel_acc_error(rng):
    ref = walk(rng, 4, 1)
    sim = ref + np.array([0.0, 0.1, 0.0])
    pc = run(sim, ref, [3])
    assert mean_mm(pc, "e_g_mpjpe") == pytest.approx(100.0, abs=1e-3)
    assert mean_mm(pc, "e_mpjpe") == pytest.approx(0.0, abs=1e-3)
    assert mean_mm(pc, "e_vel") == pytest.approx(0.0, abs=1e-3)
    assert mean_mm(pc, "e_acc") == pytest.approx(0.0, abs=1e-3)


def test_pelvis_relative_error():
    # only the pelvis is 6 cm off: the other 23 bodies are 6 cm off relative to it
    ref = np.zeros((2, 1, NB, 3))
    sim = ref.copy()
    sim[1, 0, 0, 2] = 0.06
    pc = run(sim, ref, [1])
    assert mean_mm(pc, "e_g_mpjpe") == pytest.approx(60.0 / 24, abs=1e-3)
    assert mean_mm(pc, "e_mpjpe") == pytest.approx(60.0 * 23 / 24, abs=1e-3)


def test_one_frame_spike(rng):
    # 5 frames; only frame 2 is 3 cm off (all bodies)
    ref = walk(rng, 5, 1)
    sim = ref.copy()
    sim[2, ..., 1] += 0.03
    pc = run(sim, ref, [4])
    assert mean_mm(pc, "e_g_mpjpe") == pytest.approx(30.0 / 4, abs=1e-3)
    # v_1 = +d, v_2 = -d, v_3 = 0 (from the scored steps 1 .. 4 only)
    assert mean_mm(pc, "e_vel") == pytest.approx((30 + 30 + 0) / 3, abs=1e-3)
    # a_2 = -2d, a_3 = +d over 2 samples
    assert mean_mm(pc, "e_acc") == pytest.approx((60 + 30) / 2, abs=1e-3)


def test_failure_at_the_step_and_not_before():
    ref = np.zeros((4, 4, NB, 3))
    sim = ref.copy()
    sim[2, 0, :, 0] += 0.6  # all bodies 0.6 m off at step 2 -> fails there
    sim[1:, 1, :, 0] += 0.49  # below the threshold all along
    sim[1:, 2, [4, 8, 18, 23]] += 10.0  # toes and hands are not eval bodies
    sim[3, 3, 13, 0] += 11.0  # one eval body: mean 11/20 = 0.55 m at step 3
    sim[1, 3, 12, 0] += 9.0  # and 9/20 = 0.45 m at step 1
    sim[1, 1, :, 0] += 0.5  # 0.99 m at step 1 only: the first step is not judged by distance
    pc = run(sim, ref, [3, 3, 3, 3])
    assert pc["failed"].tolist() == [True, False, False, True]
    assert pc["fail_step"].tolist() == [2, -1, -1, 3]


def test_a_diverged_world_fails_at_that_step_even_on_the_reference():
    # a diverged world is parked in the default pose, which can lie within 0.5 m of the reference
    ref = np.zeros((4, 3, NB, 3))
    m = M.ImitationMetrics(3, torch.tensor([3, 3, 2]), "cpu")
    m.begin(torch.tensor(ref[0]), torch.tensor(ref[0]))
    flags = [[False, False, False], [False, True, False], [False, True, False]]
    for k in range(1, 4):
        diverged = torch.tensor(flags[k - 1] if k < 3 else [False, False, True])
        m.update(torch.tensor(ref[k]), torch.tensor(ref[k]), diverged)
    pc = m.per_clip()
    # world 2's flag comes at step 3, past its 2 steps: not counted
    assert pc["failed"].tolist() == [False, True, False]
    assert pc["fail_step"].tolist() == [-1, 2, -1]


def test_failure_only_within_the_clip():
    ref = np.zeros((4, 2, NB, 3))
    sim = ref.copy()
    sim[3, :, :, 2] += 1.0  # step 3: beyond world 0's 2 steps, inside world 1's 3
    pc = run(sim, ref, [2, 3])
    assert pc["failed"].tolist() == [False, True]
    assert pc["fail_step"].tolist() == [-1, 3]


def test_worlds_of_different_lengths(rng):
    ref = walk(rng, 4, 3)
    sim = ref.copy()
    sim[1:, :, :, 0] += 0.02
    sim[2:, 1] += 5.0  # garbage past world 1's single step
    sim[1:, 2] += 5.0  # world 2 has no step at all (a one-frame clip)
    pc = run(sim, ref, [3, 1, 0])
    assert pc["pos_count"].tolist() == [3, 1, 0]
    assert pc["vel_count"].tolist() == [2, 0, 0]
    assert pc["acc_count"].tolist() == [1, 0, 0]
    assert pc["failed"].tolist() == [False, False, False]
    assert 1000 * float(pc["g_mpjpe_sum"][1]) == pytest.approx(20.0, abs=1e-3)
    assert float(pc["g_mpjpe_sum"][2]) == 0.0
    errs = M.per_clip_errors(pc)
    assert errs["e_g_mpjpe"][0] == pytest.approx(20.0, abs=1e-3)
    assert errs["e_acc"][1] is None and errs["e_g_mpjpe"][2] is None


def test_summary_success_only_and_all():
    ref = np.zeros((4, 2, NB, 3))
    sim = ref.copy()
    sim[1:, 0] += [0.1, 0, 0]  # success, 3 samples at 100 mm
    sim[1:3, 1] += [1.0, 0, 0]  # fails at step 2, 2 samples at 1000 mm
    pc = run(sim, ref, [3, 2])
    s = M.summarize(pc)
    assert s["succ"] == 0.5 and s["num_clips"] == 2 and s["num_failed"] == 1
    assert s["e_g_mpjpe"] == pytest.approx(100.0, abs=1e-3)
    assert s["all_e_g_mpjpe"] == pytest.approx((3 * 100 + 2 * 1000) / 5, abs=1e-3)
    assert s["num_frames"] == 3 and s["all_num_frames"] == 5
    # batches joined (with padding dropped) give the same numbers
    s2 = M.summarize([{k: v[:1] for k, v in pc.items()}, {k: v[1:] for k, v in pc.items()}])
    assert s2 == s
    joined = M.concat_per_clip([pc, pc], take=[2, 1])
    assert joined["failed"].tolist() == [False, True, False]


def test_no_successful_clip_gives_none():
    ref = np.zeros((3, 1, NB, 3))
    pc = run(ref + [0.0, 0.0, 1.0], ref, [2])  # 1 m off at both steps: fails at step 2
    s = M.summarize(pc)
    assert s["succ"] == 0.0 and s["e_g_mpjpe"] is None and s["all_e_g_mpjpe"] == pytest.approx(1000.0, abs=1e-3)


def test_pa_mpjpe_ignores_similarity_transform(rng):
    ref = walk(rng, 3, 2)
    th = 0.7
    R = np.array([[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1]])
    sim = 1.3 * ref @ R.T + np.array([0.4, -0.2, 0.1])
    sim[0] = ref[0]
    pc = run(sim, ref, [2, 2])
    assert 1000 * float(pc["pa_mpjpe_sum"].max()) < 1e-2
    assert 1000 * float(pc["g_mpjpe_sum"].min()) > 100.0
    # a mirror image is not a rotation: it keeps an error
    mirrored = ref * np.array([1.0, -1.0, 1.0])
    pc = run(mirrored, ref, [2, 2])
    assert float(pc["pa_mpjpe_sum"].min()) > 1e-3


def test_pa_mpjpe_off_by_default():
    m = M.ImitationMetrics(1, torch.tensor([1]), "cpu")
    m.begin(torch.zeros(1, NB, 3), torch.zeros(1, NB, 3))
    m.update(torch.ones(1, NB, 3), torch.zeros(1, NB, 3))
    pc = m.per_clip()
    assert "pa_mpjpe_sum" not in pc and "e_pa_mpjpe" not in M.summarize(pc)
    assert M.summarize(pc)["all_e_g_mpjpe"] == pytest.approx(1000 * 3 ** 0.5, abs=1e-3)


def test_bad_calls():
    m = M.ImitationMetrics(2, torch.tensor([1, 1]), "cpu")
    with pytest.raises(RuntimeError, match="begin"):
        m.update(torch.zeros(2, NB, 3), torch.zeros(2, NB, 3))
    with pytest.raises(ValueError, match="expected"):
        m.begin(torch.zeros(3, NB, 3), torch.zeros(3, NB, 3))
    with pytest.raises(ValueError, match="num_steps_per_world"):
        M.ImitationMetrics(2, torch.tensor([1, 1, 1]), "cpu")


# --- plain numpy version of the formulas, whole trajectories at once ---------------------------

def np_procrustes(x, y):
    mx, my = x.mean(0), y.mean(0)
    a, b = x - mx, y - my
    u, s, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    D = np.diag([1.0, 1.0, d])
    R = vt.T @ D @ u.T
    scale = np.trace(np.diag(s) @ D) / (a * a).sum()
    return np.linalg.norm(scale * a @ R.T + my - y, axis=-1)


def np_clip(sim, ref, n_frames, eval_mask):
    """One clip, sim/ref (>= n_frames, 24, 3), frame 0 first."""
    p, q = sim[:n_frames], ref[:n_frames]
    S = n_frames - 1
    d = np.linalg.norm(p - q, axis=-1)  # (N, B)
    bad = np.flatnonzero(d[2:, eval_mask].mean(1) > 0.5)  # steps 2 .. S: never at the first step
    fail_step = int(bad[0]) + 2 if bad.size else -1
    out = {"fail_step": fail_step, "n_pos": S, "n_vel": max(S - 1, 0), "n_acc": max(S - 2, 0)}
    out["g"] = d[1:].mean(1).sum()
    out["l"] = np.linalg.norm((p - p[:, :1]) - (q - q[:, :1]), axis=-1)[1:].mean(1).sum()
    out["pa"] = sum(np_procrustes(p[t], q[t]).mean() for t in range(1, n_frames))
    # velocities and accelerations of the scored steps 1 .. S (the positions PHC collects)
    ps, qs = p[1:], q[1:]
    out["v"] = np.linalg.norm(np.diff(ps, axis=0) - np.diff(qs, axis=0), axis=-1).mean(1).sum() if S >= 2 else 0.0
    acc = lambda x: x[:-2] - 2 * x[1:-1] + x[2:]  # noqa: E731
    out["a"] = np.linalg.norm(acc(ps) - acc(qs), axis=-1).mean(1).sum() if S >= 3 else 0.0
    return out


def test_against_numpy_on_random_data(rng):
    W, T = 6, 9
    ref = walk(rng, T, W)
    sim = ref + np.cumsum(rng.normal(scale=0.05, size=ref.shape), axis=0)
    sim[0] = ref[0] + rng.normal(scale=0.01, size=ref[0].shape)
    sim[5:, 2] += 0.8  # a clear failure at step 5
    n_frames = np.array([9, 7, 9, 2, 1, 4])
    pc = run(sim, ref, n_frames - 1)
    mask = M.default_eval_body_mask().numpy()
    rows = [np_clip(sim[:, w], ref[:, w], n_frames[w], mask) for w in range(W)]
    assert pc["fail_step"].tolist() == [r["fail_step"] for r in rows]
    assert pc["failed"].tolist() == [r["fail_step"] >= 0 for r in rows]
    assert bool(pc["failed"][2])
    for key, nkey, col in (("g", "n_pos", "g_mpjpe_sum"), ("l", "n_pos", "mpjpe_sum"),
                           ("pa", "n_pos", "pa_mpjpe_sum"), ("v", "n_vel", "vel_sum"),
                           ("a", "n_acc", "acc_sum")):
        np.testing.assert_allclose(pc[col].numpy(), [r[key] for r in rows], rtol=1e-4, atol=1e-5)
        cnt = {"n_pos": "pos_count", "n_vel": "vel_count", "n_acc": "acc_count"}[nkey]
        assert pc[cnt].tolist() == [r[nkey] for r in rows]
    # frame-weighted summary over the successful clips
    s = M.summarize(pc)
    ok = [r["fail_step"] < 0 for r in rows]
    g = 1000 * sum(r["g"] for r, o in zip(rows, ok) if o) / sum(r["n_pos"] for r, o in zip(rows, ok) if o)
    a = 1000 * sum(r["a"] for r in rows) / sum(r["n_acc"] for r in rows)
    assert s["e_g_mpjpe"] == pytest.approx(g, rel=1e-4)
    assert s["all_e_acc"] == pytest.approx(a, rel=1e-4)
    assert s["succ"] == pytest.approx(sum(ok) / W)
