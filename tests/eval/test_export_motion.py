"""eval.export on a motion library clip: the stage holds the clip's frames at its FK poses."""

import pathlib

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_usd_from_motion_library_clip(tmp_path):
    from pxr import Usd, UsdGeom

    from eval.export import main as export_main
    from warp_sim.data.__main__ import main as build_main
    from warp_sim.data.library import MotionData

    lib = tmp_path / "m.npz"
    assert build_main(["build", "--src", str(ROOT / "data" / "bandai-namco"), "--out", str(lib),
                       "--test-fraction", "0", "--max-clips", "2"]) == 0
    data = MotionData.load(lib)
    name = data.clip_names[0]
    out = tmp_path / "clip.usda"
    assert export_main(["usd", "--motion", str(lib), "--clip", name, "--out", str(out)]) in (0, None)
    stage = Usd.Stage.Open(str(out))
    n = int(data.clip_len[0])
    assert stage.GetEndTimeCode() == n - 1
    pelvis = next(p for p in stage.Traverse() if p.GetName() == "Pelvis" and "reference" not in str(p.GetPath()))
    xf = UsdGeom.Xformable(pelvis)
    m = xf.ComputeLocalToWorldTransform(n - 1)
    np.testing.assert_allclose(np.array(m.ExtractTranslation()), data.body_pos[n - 1, 0], atol=1e-5)
    assert export_main(["usd", "--motion", str(lib), "--clip", "no-such-clip", "--out", str(out)]) == 2

