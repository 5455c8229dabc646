"""Contact sheets and clips: tile layout (cells, upscaling, gutters), PNG/GIF round trip, atomic writes."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest

from symmgrid_mjx.render import media


def _frame(value: int, side: int = 8) -> dict[str, np.ndarray]:
    return {"wrist_1": np.full((side, side, 3), value, np.uint8),
            "wrist_2": np.full((side, side, 3), value + 100, np.uint8)}


def test_tile_rows_are_frames_columns_are_cameras_with_gutters() -> None:
    sheet = media.tile([_frame(10), _frame(20)], ["wrist_1", "wrist_2"], min_side=16)  # 8 px upscaled x2
    assert sheet.shape == (16 + 2 + 16, 16 + 2 + 16, 3) and sheet.dtype == np.uint8
    assert (sheet[:16, :16] == 10).all() and (sheet[:16, 18:] == 110).all()
    assert (sheet[18:, :16] == 20).all() and (sheet[18:, 18:] == 120).all()
    assert (sheet[16:18] == 40).all() and (sheet[:, 16:18] == 40).all()


def test_png_and_gif_round_trip(tmp_path: Path) -> None:
    img = media.tile([_frame(30)], ["wrist_1", "wrist_2"], min_side=8)
    png = media.write_png(tmp_path / "sheet.png", img)
    np.testing.assert_array_equal(imageio.imread(png)[..., :3], img)
    clip = [media.tile([_frame(v)], ["wrist_1"], min_side=8) for v in (0, 70, 150)]
    gif = media.write_gif(tmp_path / "clip.gif", clip, fps=10)
    frames = imageio.mimread(gif)
    assert len(frames) == 3
    assert [int(np.asarray(f)[..., 0].mean()) for f in frames] == pytest.approx([0, 70, 150], abs=2)


def test_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path: Path) -> None:
    path = media.write_png(tmp_path / "sheet.png", np.zeros((4, 4, 3), np.uint8))
    before = path.read_bytes()
    with pytest.raises(Exception):  # noqa: B017 - any writer error
        media.write_gif(path.with_suffix(".gif"), [np.zeros((4, 4, 3), np.uint8), np.zeros((5, 3), np.float64)])
    with pytest.raises(Exception):  # noqa: B017
        media.write_png(path, np.zeros((4, 4, 7, 2), np.uint8))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sheet.png"]
