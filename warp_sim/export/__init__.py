"""Export and inspection: rollouts (.npz), animated USD stages, headless videos and plots.

Heavy dependencies (pxr, Pillow/imageio, matplotlib, trimesh) are imported inside the functions
that need them, so importing this package is cheap.
"""

from ..terrain import Heightfield
from .plots import plot_per_clip_errors, plot_training_curves, read_jsonl_log
from .rollout import Rollout, RolloutRecorder, load_rollout, save_rollout
from .usd import terrain_trimesh, write_usd
from .video import Camera, Renderer, render_frame, write_video

__all__ = [
    "Camera", "Heightfield", "Renderer", "Rollout", "RolloutRecorder", "load_rollout", "plot_per_clip_errors",
    "plot_training_curves", "read_jsonl_log", "render_frame", "save_rollout", "terrain_trimesh",
    "write_usd", "write_video",
]
