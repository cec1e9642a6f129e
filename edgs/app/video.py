"""Frames for SfM from a video, decoded with imageio-ffmpeg: the sharpest frame (variance of the
Laplacian) of each of K segments, the segments being equal stretches of the camera's image motion
(optical flow between consecutive thumbnails, so a pause or a slow stretch does not get as many frames as
a walk; `spread="motion"`, the default) or equal stretches of time (`spread="time"`)."""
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


THUMB_SIDE = 160  # long side of the thumbnails that measure image motion, pixels


def thumbnail(image: np.ndarray, side: int = THUMB_SIDE) -> np.ndarray:
    """Grey uint8 image with long side `side` (area-downscaled)."""
    import cv2

    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    scale = side / max(grey.shape[:2])
    return cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else grey


def image_motion(previous: np.ndarray, current: np.ndarray, dis=None) -> float:
    """Median optical-flow magnitude between two thumbnails, as a fraction of their long side
    (dis: a cv2 DIS flow object to reuse; one is made when None)."""
    import cv2

    dis = dis or cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
    flow = dis.calc(previous, current, None)
    return float(np.median(np.linalg.norm(flow, axis=2))) / max(previous.shape)


def motion_segments(motion: np.ndarray, k: int, min_total: float = 0.05) -> np.ndarray:
    """Segment index of each frame for k segments of equal cumulative image motion.

    motion[i]: image motion from frame i-1 to frame i (motion[0] = 0). A video that hardly moves
    (total < min_total image widths) falls back to equal time segments. Segments a fast move jumps over
    stay empty (fewer frames are picked)."""
    total = len(motion)
    cumulative = np.cumsum(motion)
    if cumulative[-1] < min_total:
        return segment_of_frames(total, k)
    return np.minimum((cumulative / cumulative[-1] * k).astype(np.int64), k - 1)


def _decode(video: Path, total: int, desc: str):
    """Frames (H, W, 3) uint8 of the video in order (a truncated stream stops early)."""
    import imageio.v2 as imageio
    from tqdm import tqdm

    try:
        reader = imageio.get_reader(str(video), format="FFMPEG")
    except Exception as exc:
        raise SceneError(f"{video}: cannot decode this video ({_first_line(exc)})") from exc
    decoded = 0
    try:
        for frame in tqdm(reader, total=total, desc=desc, unit="frame", leave=False, disable=None):  # off without a tty
            if decoded >= total:
                break
            decoded += 1
            yield np.asarray(frame)[..., :3]
    except Exception as exc:  # a truncated stream: keep what decoded
        if decoded == 0:
            raise SceneError(f"{video}: cannot decode this video ({_first_line(exc)})") from exc
    finally:
        reader.close()


def score_frames(video: Path, total: int) -> tuple[np.ndarray, np.ndarray]:
    """(sharpness, image motion from the previous frame) of every decodable frame."""
    import cv2

    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
    scores, motion, previous = [], [], None
    for frame in _decode(video, total, "video frames (scoring)"):
        grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)  # once for both scores
        scores.append(sharpness(grey))
        small = thumbnail(grey)
        same = previous is not None and previous.shape == small.shape
        motion.append(image_motion(previous, small, dis) if same else 0.0)
        previous = small
    if not scores:
        raise SceneError(f"{video}: the video has no decodable frames")
    return np.asarray(scores), np.asarray(motion)


def pick_frames(scores: np.ndarray, segments: np.ndarray) -> list[int]:
    """The sharpest frame of each non-empty segment, in time order."""
    chosen = []
    for segment in np.unique(segments):
        members = np.flatnonzero(segments == segment)
        chosen.append(int(members[np.argmax(scores[members])]))
    return sorted(chosen)


def save_frame(path: Path, frame: np.ndarray, max_side: int | None = None) -> None:
    """PNG of an RGB frame, area-downscaled to long side `max_side` when larger (fast zlib level 1)."""
    import cv2

    scale = 1.0 if not max_side else max_side / max(frame.shape[:2])
    if scale < 1:
        frame = cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    if not cv2.imwrite(str(path), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise SceneError(f"{path}: cannot write the frame")


def extract_video_frames(video: str | Path, out_dir: str | Path, num_frames: int = 60,
                         spread: str = "motion", max_side: int | None = None) -> dict:
    """Save the sharpest frame of each of `num_frames` segments of the video (see the module).

    Frames are saved as out_dir/frame_XXXXX.png (XXXXX = index in the video, so names sort in time
    order), downscaled to long side `max_side` when given. Returns {"num_frames": frames in the video, "selected": count, "indices": chosen frame
    indices, "scores": sharpness of every frame, "motion": image motion of every frame (fraction of the
    long side), "spread": the segmentation used}.
    """
    video, out_dir = Path(video), Path(out_dir)
    if not video.is_file():
        raise SceneError(f"{video}: no such video file")
    if num_frames < 1:
        raise SceneError(f"--frames must be at least 1 (got {num_frames})")
    if spread not in ("motion", "time"):
        raise SceneError(f"frame spread must be 'motion' or 'time', got {spread!r}")
    scores, motion = score_frames(video, count_video_frames(video))
    total = len(scores)
    k = min(int(num_frames), total)
    segments = motion_segments(motion, k) if spread == "motion" else segment_of_frames(total, k)
    chosen = pick_frames(scores, segments)
    wanted = set(chosen)
    out_dir.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(_decode(video, total, "video frames (saving)")):
        if i in wanted:
            save_frame(out_dir / f"frame_{i:05d}.png", frame, max_side)
    return {"num_frames": total, "selected": len(chosen), "indices": chosen, "scores": scores.tolist(),
            "motion": motion.tolist(), "spread": spread, "max_side": max_side}


def sfm_from_video(video: str | Path, out_dir: str | Path, config=None, num_frames: int = 60,
                   spread: str = "motion", max_side: int | None = None):
    """Pick sharp frames spread along the video, then SfM on them (sequential matching when many)."""
    from edgs.scene.sfm import _temp_parent, run_sfm

    video = Path(video)
    with tempfile.TemporaryDirectory(prefix="edgs_frames_", dir=_temp_parent(out_dir)) as tmp:
        print(f"[sfm] picking up to {num_frames} sharp frames from {video.name}", flush=True)
        info = extract_video_frames(video, tmp, num_frames, spread, max_side)
        return run_sfm(tmp, out_dir, config, ordered=True, mode="video", source=video, video_info=info)


def _first_line(exc: BaseException) -> str:
    """The informative line of an ffmpeg failure (its last error line), else the first line."""
    import re

    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    errors = [line for line in lines if "rror" in line or "not found" in line or "nvalid" in line]
    text = (errors[-1] if errors else lines[0]) if lines else type(exc).__name__
    return re.sub(r"^\[[^\]]*\]\s*", "", text)[:200]
