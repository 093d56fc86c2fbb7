"""evaluation/videos.py — mp4 files of an agent's play, with the acting column and the game score drawn on every frame.

Used by `evaluate_memento_buffer.py --capture-video N` (CleanRL's --capture-video habit: the first N episodes).
A frame is what the agent sees: the newest frame of the Atari stack (84x84 grayscale, shown 2x) or the MinAtar
grid in colour (one colour per channel, each cell 16 pixels), under a bar with the column and the score. PyAV
(FFmpeg's libraries in a wheel) encodes H.264.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

BAR_PIXELS = 24  # the text bar above the game
# MinAtar channels in colour (channel k -> _PALETTE[k % len]); an empty cell is black
_PALETTE = np.array([[255, 221, 0], [230, 57, 70], [69, 123, 157], [42, 157, 143], [244, 162, 97],
                     [168, 218, 220], [233, 196, 106], [131, 56, 236], [255, 0, 110], [58, 134, 255]], np.uint8)
COLUMN_COLOURS = [(255, 255, 255), (255, 210, 0), (0, 220, 255), (255, 90, 200), (120, 255, 120)]


def render_observation(obs: np.ndarray) -> np.ndarray:
    """An RGB image of one observation: (C, 10, 10) MinAtar grid or (4, 84, 84) Atari frame stack."""
    if obs.shape[1:] == (10, 10):
        grid = np.zeros((10, 10, 3), np.uint8)
        for channel in range(obs.shape[0]):  # later channels drawn over earlier ones, as minatar's own display
            grid[obs[channel] > 0] = _PALETTE[channel % len(_PALETTE)]
        return np.repeat(np.repeat(grid, 16, 0), 16, 1)
    frame = np.repeat(np.repeat(obs[-1], 2, 0), 2, 1)
    return np.stack([frame] * 3, -1)


def annotate(image: np.ndarray, column: int, score: float) -> np.ndarray:
    """The game image under a bar that names the acting column (in its colour) and the game score."""
    h, w, _ = image.shape
    out = np.zeros((h + BAR_PIXELS, w, 3), np.uint8)
    out[BAR_PIXELS:] = image
    colour = COLUMN_COLOURS[(column - 1) % len(COLUMN_COLOURS)]
    cv2.putText(out, f"column {column}", (4, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
    cv2.putText(out, f"score {score:g}", (w // 2 + 4, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                cv2.LINE_AA)
    return out


def write_mp4(path: str | Path, frames: list[np.ndarray], fps: int = 30) -> None:
    """Encode RGB frames (all the same even size) as H.264 mp4, atomically (temp file, then os.replace)."""
    import av  # only the evaluator's --capture-video needs FFmpeg

    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".mp4")
    os.close(fd)
    try:
        with av.open(tmp, "w", format="mp4") as container:
            stream = container.add_stream("libx264", rate=fps)
            stream.height, stream.width = frames[0].shape[:2]
            stream.pix_fmt = "yuv420p"
            for frame in frames:
                for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                    container.mux(packet)
            for packet in stream.encode():  # flush the encoder
                container.mux(packet)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def count_frames(path: str | Path) -> int:
    import av

    with av.open(str(path)) as container:
        return sum(1 for _ in container.decode(video=0))
