"""Video export fails loudly and leaves the previous file when the writer fails."""

import pytest

from test_export import make_rollout, tiny_model  # noqa: F401 - the fixture
from warp_sim.export import write_video


class _SilentlyFailingWriter:
    """What imageio's ffmpeg writer amounts to when ffmpeg dies (full disk): frames are taken,
    close() returns, and the output is empty."""

    def __init__(self, path, **kw):
        self.path = path

    def append_data(self, img):
        pass

    def close(self):
        open(self.path, "wb").close()


class _RaisingWriter(_SilentlyFailingWriter):
    def close(self):
        raise OSError(28, "No space left on device")


@pytest.mark.parametrize("writer", [_SilentlyFailingWriter, _RaisingWriter])
def test_failed_mp4_write_raises_and_keeps_the_old_file(tmp_path, tiny_model, monkeypatch, writer):  # noqa: F811
    import imageio.v2 as imageio

    out = tmp_path / "clip.mp4"
    r = make_rollout(T=4, W=1)
    write_video(out, tiny_model, r, width=64, height=48)
    old = out.read_bytes()
    monkeypatch.setattr(imageio, "get_writer", writer)
    with pytest.raises(OSError, match="clip.mp4"):
        write_video(out, tiny_model, r, width=64, height=48)
    assert out.read_bytes() == old
    assert [p.name for p in tmp_path.iterdir()] == ["clip.mp4"]  # no temp file left
