"""Motion data: BVH / AMASS import, retargeting to the SMPL humanoid, cleaning, motion library.

    from warp_sim.data import bvh, retarget, amass, clean, library
    motion, rig = retarget.read_rig_bvh("clip.bvh")            # built-in Bandai Namco / CMU maps
    res = retarget.retarget_bvh(motion, warp_sim.smpl_humanoid())  # res.qpos (T, 76) at 30 Hz
    lib = library.MotionLibrary.load("motions.npz", device="cuda:0", split="train")
    state = lib.get_state(lib.sample_clips(4096), times)        # torch views, one kernel launch

CLI: ``python -m warp_sim.data build --src DIR [--src DIR] --out motions.npz --report r.json``.
"""
