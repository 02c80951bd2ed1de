"""eval.reference_height: the planted-feet ground of every clip of a cache, against its FK."""

import json

import numpy as np
import pytest

from eval import reference_height


def test_cli_reports_a_lifted_clip_and_one_on_the_ground(tmp_path, capsys):
    from warp_sim.data import library as L
    from warp_sim.data import retarget
    from warp_sim.humanoid import smpl_humanoid, standing_qpos

    model = smpl_humanoid()
    q, _, _ = retarget.ground_qpos(model, np.repeat(np.asarray(standing_qpos(model))[None], 20, axis=0))
    up = q.copy()
    up[:, 2] += 0.04
    motions = tmp_path / "m.npz"
    L.build_motion_data(model, [{"name": "ground", "qpos": q, "fps": 30.0},
                                {"name": "up4cm", "qpos": up, "fps": 30.0}]).save(motions)
    assert reference_height.main(["--motions", str(motions), "--out", str(tmp_path / "h.json"), "--top", "1"]) == 0
    out = json.loads((tmp_path / "h.json").read_text())
    rows = {r["name"]: r for r in out["per_clip"]}
    assert rows["ground"]["planted_frames"] == 40  # both feet, every frame
    # the cache stores body poses in float16 / float32: millimetres of rounding
    assert rows["ground"]["planted_height"] == pytest.approx(0.0, abs=2e-3)
    assert rows["up4cm"]["planted_height"] == pytest.approx(rows["ground"]["planted_height"] + 0.04, abs=2e-3)
    assert rows["up4cm"]["lowest_median"] == pytest.approx(0.04, abs=2e-3)
    assert out["summary"]["above_3cm"] == 1 and out["summary"]["with_planted_feet"] == 2
    printed = capsys.readouterr().out
    assert "up4cm" in printed and "  ground" not in printed  # --top 1: the highest alone


def test_cli_names_a_missing_file(tmp_path):
    with pytest.raises(SystemExit, match="no such file"):
        reference_height.main(["--motions", str(tmp_path / "none.npz")])
