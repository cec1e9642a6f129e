"""Frames for SfM from a video: the sharpest frame (variance of the Laplacian) of each of
K equal segments, decoded with imageio-ffmpeg."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from edgs.errors import SceneError

VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv")


def is_video(path: str | Path) -> bool:
    """A file with a video extension (its content is checked when decoding)."""
    path = Path(path)
    return path.is_file() and path.suffix.lower() in VIDEO_EXTENSIONS


def sharpness(image: np.ndarray, max_side: int = 960) -> float:
    """Variance of the Laplacian of the grey image (higher = sharper).

    Images are downscaled to `max_side` first so that the score is comparable between
    frames of one video and cheap to compute.
    """
    import cv2

    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    scale = max_side / max(grey.shape[:2])
    if scale < 1:
        grey = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def count_video_frames(video: str | Path) -> int:
    """Number of decodable frames (ffmpeg decodes the stream once). SceneError if none."""
    import imageio_ffmpeg

    video = Path(video)
    try:
        n_frames, _ = imageio_ffmpeg.count_frames_and_secs(str(video))
    except Exception as exc:  # ffmpeg reports undecodable files in several ways
        raise SceneError(f"{video}: cannot decode this video ({_first_line(exc)})") from exc
    if n_frames <= 0:
        raise SceneError(f"{video}: the video has no decodable frames")
    return int(n_frames)


def segment_of_frames(total: int, k: int) -> np.ndarray:
    """Segment index of each of `total` frames for k equal segments:
    segment s holds frames [floor(s * total / k), floor((s + 1) * total / k))."""
    return (np.arange(total) * k) // total


def extract_video_frames(video: str | Path, out_dir: str | Path, num_frames: int = 60) -> dict:
    """Split the video into `num_frames` equal segments and save the sharpest frame of each.

    Frames are saved as out_dir/frame_XXXXX.png (XXXXX = index in the video, so names sort
    in time order). Returns {"num_frames": frames in the video, "selected": count,
    "indices": chosen frame indices, "scores": sharpness of every frame}.
    """
    import imageio.v2 as imageio
    from tqdm import tqdm

    video, out_dir = Path(video), Path(out_dir)
    if not video.is_file():
        raise SceneError(f"{video}: no such video file")
    if num_frames < 1:
        raise SceneError(f"--frames must be at least 1 (got {num_frames})")
    total = count_video_frames(video)
    k = min(int(num_frames), total)
    segment_of = segment_of_frames(total, k)
    out_dir.mkdir(parents=True, exist_ok=True)
    # frames arrive in order, so only the current segment's best frame is held in memory
    chosen: list[int] = []
    scores: list[float] = []
    best = {"segment": -1, "score": -1.0, "frame": None, "index": -1}

    def flush() -> None:
        if best["frame"] is not None:
            imageio.imwrite(out_dir / f"frame_{best['index']:05d}.png", best["frame"])
            chosen.append(int(best["index"]))

    try:
        reader = imageio.get_reader(str(video), format="FFMPEG")
    except Exception as exc:
        raise SceneError(f"{video}: cannot decode this video ({_first_line(exc)})") from exc
    try:
        for i, frame in enumerate(tqdm(reader, total=total, desc="video frames", unit="frame", leave=False)):
            if i >= total:
                break
            frame = np.asarray(frame)[..., :3]
            score = sharpness(frame)
            scores.append(score)
            segment = int(segment_of[i])
            if segment != best["segment"]:
                flush()
                best.update(segment=segment, score=-1.0, frame=None, index=-1)
            if score > best["score"]:
                best.update(score=score, frame=frame.copy(), index=i)
    except Exception as exc:  # a truncated stream: keep what decoded
        if not scores:
            raise SceneError(f"{video}: cannot decode this video ({_first_line(exc)})") from exc
    finally:
        reader.close()
    flush()
    if not scores:
        raise SceneError(f"{video}: the video has no decodable frames")
    return {"num_frames": len(scores), "selected": len(chosen), "indices": chosen, "scores": scores}


def sfm_from_video(video: str | Path, out_dir: str | Path, config=None, num_frames: int = 60):
    """Pick sharp frames from the video, then SfM on them (sequential matching when many)."""
    from edgs.scene.sfm import _temp_parent, run_sfm

    video = Path(video)
    with tempfile.TemporaryDirectory(prefix="edgs_frames_", dir=_temp_parent(out_dir)) as tmp:
        print(f"[sfm] picking up to {num_frames} sharp frames from {video.name}", flush=True)
        info = extract_video_frames(video, tmp, num_frames)
        return run_sfm(tmp, out_dir, config, ordered=True, mode="video", source=video, video_info=info)


def _first_line(exc: BaseException) -> str:
    """The informative line of an ffmpeg failure (its last error line), else the first line."""
    import re

    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    errors = [line for line in lines if "rror" in line or "not found" in line or "nvalid" in line]
    text = (errors[-1] if errors else lines[0]) if lines else type(exc).__name__
    return re.sub(r"^\[[^\]]*\]\s*", "", text)[:200]
