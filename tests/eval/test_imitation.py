"""eval.imitation: batching, ordering, padding and the JSON, with a fake env and policy; plus a
run on the real ImitationEnv when it exists."""

import json
import types

import numpy as np
import pytest
import torch

from eval import imitation

NB = 24
OBS, ACT = 5, 3


class FakeLibrary:
    """Clips of given lengths; clip c's reference is a random walk, its 'simulation' is the
    reference + 1 cm * (c + 1) in x from step 1 on (clips in `fail_at` jump 1 m at that step)."""

    def __init__(self, lengths, fail_at=None, seed=0):
        rng = np.random.default_rng(seed)
        self.data = types.SimpleNamespace(clip_len=np.asarray(lengths, dtype=np.int32),
                                          clip_fps=np.full(len(lengths), 30.0, dtype=np.float32))
        self.clip_names = [f"clip{c}" for c in range(len(lengths))]
        self.ref = [np.cumsum(rng.normal(scale=0.01, size=(n, NB, 3)), axis=0) for n in lengths]
        self.fail_at = dict(fail_at or {})

    @property
    def num_clips(self):
        return len(self.clip_names)

    def sim(self, c, k):
        p = self.ref[c][min(k, len(self.ref[c]) - 1)].copy()
        if k >= 1:
            p[:, 0] += 0.01 * (c + 1)
        if c in self.fail_at and k >= self.fail_at[c]:
            p[:, 2] += 1.0
        return p


class FakeEnv:
    def __init__(self, library, n):
        self.lib, self.num_worlds, self.obs_dim, self.act_dim = library, n, OBS, ACT
        self.started = []

    def _pos(self, fn):
        return torch.as_tensor(np.stack([fn(int(c), self.k) for c in self.ids]), dtype=torch.float32)

    def _ref(self, c, k):
        return self.lib.ref[c][min(k, len(self.lib.ref[c]) - 1)]

    def start_clips(self, clip_ids):
        assert clip_ids.dtype == torch.long and clip_ids.shape == (self.num_worlds,)
        self.ids, self.k = clip_ids.tolist(), 0
        self.started.append(list(self.ids))
        return torch.zeros(self.num_worlds, OBS)

    @property
    def current_body_pos(self):
        return self._pos(self.lib.sim)

    @property
    def current_ref_body_pos(self):
        return self._pos(self._ref)

    def step(self, actions):
        assert actions.shape == (self.num_worlds, ACT)
        self.k += 1
        info = {"body_pos": self._pos(self.lib.sim), "ref_body_pos": self._pos(self._ref)}
        z = torch.zeros(self.num_worlds)
        return torch.zeros(self.num_worlds, OBS), z, z.bool(), info


class FakePolicy:
    obs_dim, act_dim, env_config = OBS, ACT, {"substeps": 4}

    def __call__(self, obs):
        assert obs.shape[1] == OBS
        return torch.zeros(obs.shape[0], ACT)


def test_evaluate_orders_pads_and_scores():
    lib = FakeLibrary([3, 6, 2, 5, 4], fail_at={3: 2})
    envs = []

    def make_env(n):
        envs.append(FakeEnv(lib, n))
        return envs[-1]

    res = imitation.evaluate(FakePolicy(), lib, make_env, num_worlds=2, device="cpu")
    assert len(envs) == 1 and envs[0].num_worlds == 2
    # longest first; the last batch padded with its own clip
    assert envs[0].started == [[1, 3], [4, 0], [2, 2]]
    rows = res["per_clip"]
    assert [r["name"] for r in rows] == ["clip1", "clip3", "clip4", "clip0", "clip2"]
    assert [r["frames"] for r in rows] == [6, 5, 4, 3, 2]
    by = {r["name"]: r for r in rows}
    for c in (0, 1, 2, 4):
        assert by[f"clip{c}"]["success"] and by[f"clip{c}"]["fail_step"] == -1
        assert by[f"clip{c}"]["e_g_mpjpe"] == pytest.approx(10.0 * (c + 1), abs=1e-3)
        assert by[f"clip{c}"]["e_mpjpe"] == pytest.approx(0.0, abs=1e-3)
    assert not by["clip3"]["success"] and by["clip3"]["fail_step"] == 2
    assert res["failed_clips"] == ["clip3"]
    assert "e_pa_mpjpe" not in res["summary"]  # off unless asked for
    s = res["summary"]
    assert s["succ"] == pytest.approx(0.8) and s["num_clips"] == 5
    # frame-weighted over the successful clips: (5*20 + 3*50 + 2*10 + 1*30) / 11 steps
    assert s["e_g_mpjpe"] == pytest.approx((5 * 20 + 3 * 50 + 2 * 10 + 1 * 30) / 11, abs=1e-3)
    assert s["num_frames"] == 11 and s["all_num_frames"] == 15


def test_more_worlds_than_clips():
    lib = FakeLibrary([4, 2])
    envs = []
    res = imitation.evaluate(FakePolicy(), lib, lambda n: envs.append(FakeEnv(lib, n)) or envs[-1],
                             num_worlds=64, device="cpu")
    assert envs[0].num_worlds == 2 and envs[0].started == [[0, 1]]
    assert res["summary"]["succ"] == 1.0


def test_clip_steps():
    assert imitation.clip_steps(np.array([1, 2, 31]), np.array([30.0] * 3), 1 / 30).tolist() == [0, 1, 30]
    assert imitation.clip_steps(np.array([61]), np.array([60.0]), 1 / 30).tolist() == [30]
    # every length up to 20,001 frames (11 min) gives N - 1 at 30 fps and 30 Hz: the float32
    # duration the trainers' clip evaluators once used fell one short from 1,927 frames on
    lengths = np.arange(2, 20_002)
    np.testing.assert_array_equal(imitation.clip_steps(lengths, np.full(lengths.shape, 30.0), 1 / 30), lengths - 1)


def test_main_writes_json(tmp_path, monkeypatch, capsys):
    lib = FakeLibrary([3, 5, 4], fail_at={0: 1})
    seen = {}

    def load_library(path, device, split):
        seen["split"] = split
        return lib

    def make_env(library, n, device, config, step_layout="fused"):
        seen["config"], seen["step_layout"] = config, step_layout
        return FakeEnv(library, n)

    monkeypatch.setattr(imitation, "load_any_policy", lambda path, device: FakePolicy())
    monkeypatch.setattr(imitation, "_load_library", load_library)
    monkeypatch.setattr(imitation, "_make_env", make_env)
    ckpt, motions, out = tmp_path / "p.pt", tmp_path / "m.npz", tmp_path / "sub" / "metrics.json"
    ckpt.write_bytes(b"x")
    motions.write_bytes(b"x")
    imitation.main(["--ckpt", str(ckpt), "--motions", str(motions), "--split", "all", "--device", "cpu",
                    "--out", str(out), "--worlds", "2", "--pa-mpjpe", "--step-layout", "compact"])
    assert seen["step_layout"] == "compact"  # reaches the env
    assert seen["split"] is None
    # the eval protocol was applied to the checkpoint's env config
    assert seen["config"].use_eval_rule and not seen["config"].random_heading and seen["config"].substeps == 4
    d = json.loads(out.read_text())
    assert set(d) >= {"summary", "per_clip", "failed_clips", "ckpt", "motions", "split", "device", "wall_time_s"}
    assert d["failed_clips"] == ["clip0"] and d["split"] == "all" and d["device"] == "cpu"
    assert set(d["summary"]) >= {"succ", "e_g_mpjpe", "e_mpjpe", "e_acc", "e_vel", "all_e_g_mpjpe",
                                 "all_e_acc", "num_clips", "num_failed"}
    assert d["summary"]["succ"] == pytest.approx(2 / 3)
    assert d["summary"]["e_pa_mpjpe"] == pytest.approx(0.0, abs=1e-2)
    assert [r["name"] for r in d["per_clip"]] == ["clip1", "clip2", "clip0"]
    assert set(d["per_clip"][0]) >= {"name", "frames", "success", "fail_step", "e_g_mpjpe", "e_mpjpe",
                                     "e_acc", "e_vel"}
    printed = capsys.readouterr().out
    assert "Succ" in printed and "All" in printed and "clip0" in printed


def test_main_rejects_missing_files(tmp_path):
    with pytest.raises(SystemExit, match="--ckpt"):
        imitation.main(["--ckpt", str(tmp_path / "none.pt"), "--motions", str(tmp_path / "m.npz")])


def test_main_rejects_a_bad_out_path_and_device_before_evaluating(tmp_path):
    for name in ("c.pt", "m.npz"):
        (tmp_path / name).write_bytes(b"x")  # never read: the flags are checked first
    (tmp_path / "blocker").write_text("a file where a folder is needed")
    base = ["--ckpt", str(tmp_path / "c.pt"), "--motions", str(tmp_path / "m.npz")]
    with pytest.raises(SystemExit, match="--out .*cannot make its folder"):
        imitation.main(base + ["--out", str(tmp_path / "blocker" / "metrics.json")])
    with pytest.raises(SystemExit, match="not a writable file path"):
        imitation.main(base + ["--out", str(tmp_path)])
    with pytest.raises(ValueError, match=r"--device 'gpu7': expected cpu, cuda or cuda:N"):
        imitation.main(base + ["--device", "gpu7"])


# --- the real environment, once it is in the tree -----------------------------------------------

def _real_env_or_skip():
    try:
        from warp_sim.envs import ImitationEnv  # noqa: F401
    except ImportError as e:
        pytest.skip(f"warp_sim.envs.ImitationEnv not available yet ({e})")
    try:
        import train.policy  # noqa: F401
    except ImportError as e:
        pytest.skip(f"train.policy not available yet ({e})")


def test_real_env_and_policy_end_to_end(tmp_path):
    _real_env_or_skip()
    from safetensors.torch import save_file

    from train.networks import Actor
    from train.policy import POLICY_KIND
    from warp_sim.data import library as L
    from warp_sim.humanoid import smpl_humanoid, standing_qpos

    model = smpl_humanoid()
    q = standing_qpos(model)
    clips = [{"name": f"stand{n}", "qpos": np.repeat(q[None], n, axis=0), "fps": 30.0} for n in (4, 6, 3)]
    motions = tmp_path / "m.npz"
    L.build_motion_data(model, clips).save(motions)
    # the policy's dimensions are the env's
    lib = L.MotionLibrary.load(motions, "cpu")
    probe = imitation._make_env(lib, 1, "cpu", imitation._eval_config({}))
    obs_dim, act_dim = probe.obs_dim, probe.act_dim
    del probe
    actor = Actor(obs_dim, act_dim, (16,), "silu")  # near-zero actions: hold the rest pose
    tensors = {f"actor.{k}": v.contiguous() for k, v in actor.state_dict().items()}
    tensors["obs_mean"], tensors["obs_var"] = torch.zeros(obs_dim), torch.ones(obs_dim)
    meta = {"kind": POLICY_KIND, "obs_dim": obs_dim, "act_dim": act_dim, "actor_hidden": [16],
            "activation": "silu", "normalize_obs": True, "env_config": {}, "samples": 0, "iteration": 0}
    ckpt = tmp_path / "policy.safetensors"
    save_file(tensors, str(ckpt), metadata={"policy": json.dumps(meta)})

    out = tmp_path / "metrics.json"
    imitation.main(["--ckpt", str(ckpt), "--motions", str(motions), "--split", "all", "--device", "cpu",
                    "--worlds", "2", "--out", str(out)])
    d = json.loads(out.read_text())
    assert [r["name"] for r in d["per_clip"]] == ["stand6", "stand4", "stand3"]
    for r in d["per_clip"]:
        # a standing reference and a still policy: no failure within 5 steps, small finite errors
        assert r["success"] and r["fail_step"] == -1
        assert r["e_g_mpjpe"] is not None and 0.0 <= r["e_g_mpjpe"] < 200.0
    assert d["summary"]["succ"] == 1.0 and d["summary"]["num_frames"] == 5 + 3 + 2
    # another step layout is speed only: on the CPU the same states, so the same metrics
    tiled = tmp_path / "tiled.json"
    imitation.main(["--ckpt", str(ckpt), "--motions", str(motions), "--split", "all", "--device", "cpu",
                    "--worlds", "2", "--out", str(tiled), "--step-layout", "tiled"])
    t = json.loads(tiled.read_text())
    assert t["step_layout"] == "tiled" and d["step_layout"] == "fused"
    assert t["per_clip"] == d["per_clip"] and t["summary"] == d["summary"]
