"""GIF / MP4 writers: a GIF round trip keeps frame count, size and frame rate;
malformed frames are refused with errors naming the field; annotate draws."""
from __future__ import annotations

import numpy as np
import pytest

from torchprobe.report import video

Image = pytest.importorskip("PIL.Image")


def frames(F=5, H=12, W=16):
    """F distinct frames (GIF writers merge identical consecutive ones)."""
    out = np.zeros((F, H, W, 3), dtype=np.uint8)
    for i in range(F):
        out[i, ..., 0] = 40 * i
        out[i, i % H, :, 1] = 255
    return out


def test_gif_round_trip(tmp_path):
    f = frames()
    path = video.write_gif(f, tmp_path / "sub" / "ep.gif", fps=10)
    assert path.exists() and path.stat().st_size > 0
    with Image.open(path) as im:
        assert im.n_frames == 5
        assert im.size == (16, 12)  # (W, H)
        assert im.info["duration"] == 100  # ms per frame at 10 fps
        im.seek(3)
        back = np.asarray(im.convert("RGB"))
    np.testing.assert_allclose(back[..., 0].astype(float), 120.0, atol=8)  # palette quantisation only


def test_gif_bytes_scaled():
    data = video.gif_bytes(frames(H=20, W=40), fps=5, scale=0.5)
    assert data[:4] == b"GIF8"
    import io
    with Image.open(io.BytesIO(data)) as im:
        assert im.size == (20, 10) and im.info["duration"] == 200


@pytest.mark.parametrize("bad, err, words", [
    (np.zeros((2, 4, 4, 3), dtype=np.float64), TypeError, ["frames", "uint8", "float64"]),
    (np.zeros((4, 4, 3), dtype=np.uint8), ValueError, ["frames", "(F, H, W, 3)"]),
    (np.zeros((2, 4, 4, 4), dtype=np.uint8), ValueError, ["frames", "(2, 4, 4, 4)"]),
    (np.zeros((0, 4, 4, 3), dtype=np.uint8), ValueError, ["frames", "at least one"]),
    ([[0]], TypeError, ["frames", "numpy array"]),
])
def test_bad_frames(tmp_path, bad, err, words):
    with pytest.raises(err) as e:
        video.write_gif(bad, tmp_path / "x.gif")
    for w in words:
        assert w in str(e.value)
    assert not (tmp_path / "x.gif").exists()


def test_bad_fps(tmp_path):
    with pytest.raises(ValueError, match="fps"):
        video.write_gif(frames(), tmp_path / "x.gif", fps=0)


def test_mp4_or_clear_error(tmp_path):
    if not video.mp4_available():
        with pytest.raises(ImportError, match="imageio-ffmpeg"):
            video.write_mp4(frames(H=11, W=15), tmp_path / "x.mp4")
        return
    import imageio.v2 as imageio
    path = video.write_mp4(frames(H=11, W=15), tmp_path / "x.mp4")  # odd sizes are padded
    back = imageio.mimread(str(path))
    assert len(back) == 5 and back[0].shape[:2] == (12, 16)


def test_annotate():
    f = frames(F=3, H=30, W=60) * 0
    out = video.annotate(f, ["A", None, "step 2"], background=None)
    assert out.shape == f.shape and out.dtype == np.uint8
    assert out[0].any() and not out[1].any() and out[2].any()
    assert not f.any()  # input untouched
    assert video.annotate(f, "same").any(axis=(1, 2, 3)).all()
    with pytest.raises(ValueError, match="texts"):
        video.annotate(f, ["a", "b"])
