"""Video files as input (mp4, mov, mkv, webm, ...): every PyAV call of the project. One streaming pass decodes the
video, lets ``keyframes.KeyframeSelector`` choose frames, and writes only the kept ones, upright and lossless, to a
temporary folder that a lazy image source reads (removed by ``close()``, or when the source is collected or the
process ends).
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
import weakref
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seqplanes import validate
from seqplanes.errors import InputError
from seqplanes.io.frames import ImageSource, user_intrinsics
from seqplanes.io.keyframes import KeyframeOptions, KeyframeSelector
from seqplanes.io.paths import refuse_special_file
from seqplanes.io.sequence_folder import IMAGE_SUFFIXES
from seqplanes.progress import Progress, no_progress
from seqplanes.types import Frames, FrameSource, VideoInput

log = logging.getLogger("seqplanes")

VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".mkv", ".webm", ".avi")
# kept frames are cached losslessly, as PNG with the fastest compression: 110 / 60 ms of CPU to write / read a 1080p
# frame, 1.5 MB (JPEG q95: 7 / 21 ms, 0.3 MB, 0.6-1.1 grey levels of error; docs/architecture.md, "Frames of a video")
CACHE_SUFFIX, CACHE_LEVEL = ".png", 1
_HINT = "give an mp4, mov, mkv or webm video (or a folder of images)"


@dataclass(frozen=True)
class DecodedFrame:
    """One decoded frame, as stored (not yet turned upright)."""

    index: int  # 0-based index in the decoded stream
    time_s: float  # presentation time: pts * time_base (the first frame's time where pts is missing)
    frame: object  # the av.VideoFrame


def _import_av():
    try:
        import av
    except ImportError as e:  # a dependency, but an install can lack it
        raise InputError(f"reading a video needs PyAV ({e}); install it with `pip install av`") from None
    return av


def _is_image_format(container) -> bool:
    """A still image that FFmpeg opens as a one-frame video (png_pipe, jpeg_pipe, image2)."""
    names = set(str(container.format.name).split(","))
    return bool(names & {"image2", "image2pipe"}) or any(n.endswith("_pipe") for n in names)


def is_video_file(path: str | Path) -> bool:
    """Whether ``path`` names a video: a file with a video suffix (mp4, mov, mkv, webm, ...), or a file that FFmpeg
    opens as a container with a video stream (a video without or with another suffix). Nothing is decoded."""
    path = Path(path)
    if path.suffix.lower() in VIDEO_SUFFIXES:
        return not path.is_dir()
    if not path.is_file() or path.suffix.lower() in IMAGE_SUFFIXES:
        return False
    av = _import_av()
    try:
        with av.open(str(path), mode="r") as container:
            return bool(container.streams.video) and not _is_image_format(container)
    except (av.FFmpegError, OSError, UnicodeDecodeError, ValueError):
        return False


def _open(path: Path):
    av = _import_av()
    refuse_special_file(path, "video")
    if not path.exists():
        raise InputError(f"video {path} does not exist; {_HINT}")
    try:
        container = av.open(str(path), mode="r")
    except (av.FFmpegError, OSError, UnicodeDecodeError, ValueError) as e:
        raise InputError(f"{path} is not a readable video ({_reason(e)}): it is truncated, damaged or not a video; "
                         "re-export or re-copy it") from None
    if _is_image_format(container):
        container.close()
        raise InputError(f"{path} is a still image, not a video; put images in a folder and give the folder")
    if not container.streams.video:
        kinds = sorted({s.type for s in container.streams}) or ["none"]
        container.close()
        raise InputError(f"{path} has no video stream (streams: {', '.join(kinds)}); {_HINT}")
    return container


def _reason(e: BaseException) -> str:
    text = getattr(e, "strerror", None) or str(e)
    return str(text).split(": '")[0].strip() or type(e).__name__


def _display_rotation(frame, stream_metadata: dict) -> int:
    """The counter-clockwise quarter turns, in degrees (0, 90, 180 or 270), that show ``frame`` upright: the
    frame's display matrix (``VideoFrame.rotation``, PyAV >= 14), else the stream's legacy ``rotate`` tag
    (clockwise degrees). Other angles are rounded to a quarter turn with a warning."""
    angle = getattr(frame, "rotation", None)
    if angle is None:
        try:
            angle = -float(stream_metadata.get("rotate", 0))
        except (TypeError, ValueError):
            angle = 0.0
    angle = float(angle)
    quarter = int(round(angle / 90.0)) % 4 * 90
    if abs(((angle - quarter) + 180) % 360 - 180) > 1:
        log.warning("warning: the video's display rotation %.1f deg is not a quarter turn; frames are turned by %d",
                    angle, quarter)
    return quarter


def upright(image: np.ndarray, rotation_deg: int) -> np.ndarray:
    """``image [H, W, C]`` turned counter-clockwise by ``rotation_deg`` (a multiple of 90), as a player shows it."""
    return np.ascontiguousarray(np.rot90(image, k=(rotation_deg // 90) % 4))


def decode_frames(path: str | Path, container=None) -> Iterator[DecodedFrame]:
    """The frames of the first video stream of ``path`` in presentation order, streamed (one frame in memory at a
    time). ``InputError`` when decoding fails part way (a damaged file)."""
    av = _import_av()
    own = container is None
    container = _open(Path(path)) if own else container
    try:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        index, last_time = 0, 0.0
        try:
            for frame in container.decode(stream):
                t = frame.time if frame.pts is not None and frame.time is not None else last_time
                yield DecodedFrame(index=index, time_s=float(t), frame=frame)
                index, last_time = index + 1, float(t)
        except (av.FFmpegError, OSError) as e:
            raise InputError(f"{path}: cannot decode frame {index} ({_reason(e)}): the file is truncated or "
                             "damaged; re-copy or re-export it") from None
    finally:
        if own:
            container.close()


@dataclass(frozen=True)
class VideoInfo:
    """What the container says about a video, before decoding it all."""

    width: int  # of the frames as shown (after the display rotation)
    height: int
    rotation_deg: int  # counter-clockwise quarter turns that show the stored frames upright
    frame_rate: float | None  # the stream's average rate (frames per second), None when unknown
    duration_s: float | None
    frame_count: int | None  # from the container, or duration x rate; None when neither is known
    indexed_frames: int | None = None  # the frame count the container's index lists (mp4, mov), None without one


def _stream_estimates(container) -> tuple[float | None, float | None, int | None, int | None]:
    stream = container.streams.video[0]
    rate = float(stream.average_rate) if stream.average_rate else None
    duration = None
    if stream.duration is not None and stream.time_base is not None:
        duration = float(stream.duration * stream.time_base)
    elif container.duration is not None:
        duration = container.duration / 1_000_000  # AV_TIME_BASE
    indexed = int(stream.frames) if stream.frames else None
    count = indexed
    if count is None and duration is not None and rate:
        count = int(round(duration * rate))
    return rate, duration, count, indexed


def probe_video(path: str | Path) -> VideoInfo:
    """The size (upright), rotation, rate, duration and frame count of ``path``; decodes the first frame only.
    ``InputError`` for a file that is not a readable video or has no decodable frame."""
    path = Path(path)
    with _open(path) as container:
        rate, duration, count, indexed = _stream_estimates(container)
        first = next(decode_frames(path, container), None)
        if first is None:
            raise InputError(f"{path} holds no decodable video frame: it is empty or damaged; re-export it")
        rotation = _display_rotation(first.frame, dict(container.streams.video[0].metadata))
        w, h = first.frame.width, first.frame.height
    if rotation in (90, 270):
        w, h = h, w
    w, h = validate.image_size(int(w), int(h), str(path))
    return VideoInfo(width=w, height=h, rotation_deg=rotation, frame_rate=rate, duration_s=duration,
                     frame_count=count, indexed_frames=indexed)


def _grey(frame, long_side: int) -> np.ndarray:
    """``frame`` as a grey image whose long side is at most ``long_side`` (area-averaged by FFmpeg)."""
    w, h = frame.width, frame.height
    s = min(1.0, long_side / max(w, h))
    size = (max(8, round(w * s)), max(8, round(h * s)))
    return frame.reformat(width=size[0], height=size[1], format="gray", interpolation="AREA").to_ndarray()


class VideoFrameSource(ImageSource):
    """The kept frames of a video, cached as PNG files in a temporary folder and decoded lazily like a folder of
    images; :meth:`close` removes the folder (also run when the source is collected or the process exits)."""

    def __init__(self, paths, width: int, height: int, folder: Path):
        super().__init__(paths, width, height)
        self.folder = Path(folder)
        self._cleanup = weakref.finalize(self, shutil.rmtree, str(self.folder), True)

    def close(self) -> None:
        self._cleanup()

    def __enter__(self) -> VideoFrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"VideoFrameSource({len(self)} frames, {self.width}x{self.height}, {self.folder})"


def _cache_folder() -> Path:
    return Path(tempfile.mkdtemp(prefix="seqplanes-video-"))


def read_video(
    path: str | Path,
    *,
    intrinsics: str | Path | None = None,
    fov_deg: float | None = None,
    K: np.ndarray | None = None,
    intrinsics_required: bool = True,
    keyframes: KeyframeOptions | None = None,
    progress: Progress | None = None,
) -> Frames:
    """Decode the video ``path`` in one streaming pass and keep the frames ``keyframes`` chooses
    (:class:`~seqplanes.io.keyframes.KeyframeOptions`: by content by default, or every ``stride``-th frame, or
    ``fps`` per second), upright, as lazy :class:`~seqplanes.types.Frames` whose ``sources`` give each frame's
    index in the decoded stream and timestamp. Intrinsics (of the upright frames) come from ``intrinsics`` or
    ``fov_deg``, or ``K`` itself (``[3, 3]``: a sequence folder's, for the evaluation); with none of them the video
    is refused, unless ``intrinsics_required`` is False: then ``Frames.K`` is None for
    ``calibration.with_intrinsics`` to estimate from the kept frames. Bad input raises ``InputError`` before
    anything is written (the cache folder is removed again)."""
    from PIL import Image

    path = Path(path)
    progress = progress or no_progress
    options = keyframes or KeyframeOptions()
    info = probe_video(path)
    found = user_intrinsics(intrinsics, fov_deg, info.width, info.height)
    if found is None and K is not None:
        found = validate.intrinsics_for_image(validate.intrinsics(K, "`K`"), info.width, info.height, "`K`"), "K"
    if found is None and intrinsics_required:
        raise InputError(f"no intrinsics for the video {path}: pass `intrinsics` K.txt (3x3 or 'fx fy cx cy') or "
                         "`fov_deg` DEGREES (the horizontal field of view)")
    K, k_source = found if found is not None else (None, "")
    selector = KeyframeSelector(options)
    folder = _cache_folder()
    paths, sources = [], []
    t0 = time.perf_counter()
    stream = decode_frames(path)
    try:
        decoded = 0
        for item in progress(stream, desc="decoding video", total=info.frame_count):
            decoded += 1
            track = sharp = None
            if options.needs_images:
                track, sharp = _grey(item.frame, options.track_size), _grey(item.frame, options.sharp_size)
            if not selector.decide(item.index, item.time_s, track, sharp).keep:
                if selector.done:
                    break
                continue
            image = upright(item.frame.to_ndarray(format="rgb24"), info.rotation_deg)
            if image.shape[:2] != (info.height, info.width):
                raise InputError(f"{path}: frame {item.index} is {image.shape[1]}x{image.shape[0]} but the video "
                                 f"starts at {info.width}x{info.height}; re-encode it at one size")
            name = f"{item.index:06d}{CACHE_SUFFIX}"
            Image.fromarray(image).save(folder / name, compress_level=CACHE_LEVEL)
            paths.append(folder / name)
            sources.append(FrameSource(video_frame=item.index, time_s=item.time_s))
            if selector.done:
                break
        if not paths:
            raise InputError(f"{path} holds no decodable video frame: it is empty or damaged; re-export it")
        if not selector.done:
            _check_complete(path, decoded, info.indexed_frames)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    finally:
        stream.close()  # the container, also when max_frames stopped the pass early
    counts = dict(selector.counts)
    video = VideoInput(file=str(path), rule=options.rule, decoded=decoded, kept=len(paths),
                       dropped={k: v for k, v in counts.items() if k != "kept"}, rotation_deg=info.rotation_deg,
                       frame_rate=info.frame_rate, duration_s=info.duration_s, seconds=time.perf_counter() - t0,
                       options=_selection_options(options))
    return Frames(
        images=VideoFrameSource(paths, info.width, info.height, folder),
        names=tuple(p.name for p in paths),
        K=K,
        width=info.width,
        height=info.height,
        intrinsics_source=k_source,
        root=str(path),
        sources=tuple(sources),
        video=video,
    )


def _check_complete(path: Path, decoded: int, indexed: int | None) -> None:
    """``InputError`` when the data ends long before the frames the container's index lists (a copy cut short:
    FFmpeg decodes what is there and stops without an error)."""
    if indexed is not None and decoded < indexed - max(2, indexed // 100):
        raise InputError(f"{path} is truncated: its index lists {indexed} frames but only {decoded} decode; re-copy "
                         "the file, or re-export it")


def _selection_options(options: KeyframeOptions) -> dict:
    if options.rule == "stride":
        return {"stride": options.stride, "max_frames": options.max_frames}
    if options.rule == "fps":
        return {"fps": options.fps, "max_frames": options.max_frames}
    return {"min_motion": options.min_motion, "max_motion": options.max_motion, "min_tracks": options.min_tracks,
            "blur_ratio": options.blur_ratio, "duplicate_level": options.duplicate_level,
            "max_frames": options.max_frames}


def write_video(path: str | Path, frames, *, fps: float = 30.0, rotation_deg: int = 0, crf: int = 18,
                codec: str = "libx264", times_s=None) -> Path:
    """Write ``frames`` (an iterable of ``[H, W, 3]`` uint8 RGB, one size) as an H.264 video (yuv420p) at ``fps``,
    tagged with a display rotation of ``rotation_deg`` counter-clockwise (how a phone stores portrait video:
    store the frames turned by ``-rotation_deg``). ``times_s``: per-frame presentation times (variable frame rate)
    instead of ``i / fps``. For tests, benchmarks and users who turn a folder into a video."""
    av = _import_av()
    from fractions import Fraction

    path = Path(path)
    time_base = Fraction(1, 90000)
    with av.open(str(path), mode="w") as container:
        stream = None
        for i, image in enumerate(frames):
            image = np.ascontiguousarray(image, dtype=np.uint8)
            if stream is None:
                stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1001))
                stream.width, stream.height = image.shape[1], image.shape[0]
                stream.pix_fmt = "yuv420p"
                stream.options = {"crf": str(crf)}
                stream.codec_context.time_base = time_base
                if rotation_deg:
                    if not hasattr(stream, "set_display_rotation"):
                        raise RuntimeError("write_video: tagging a rotation needs a PyAV with "
                                           "VideoStream.set_display_rotation (18.1 has it)")
                    stream.set_display_rotation(float(rotation_deg))
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            t = i / fps if times_s is None else float(times_s[i])
            frame.pts, frame.time_base = int(round(t / time_base)), time_base
            for packet in stream.encode(frame):
                container.mux(packet)
        if stream is None:
            raise ValueError("write_video: no frames")
        for packet in stream.encode():
            container.mux(packet)
    return path


__all__ = ["VIDEO_SUFFIXES", "VideoFrameSource", "VideoInfo", "decode_frames", "is_video_file",
           "probe_video", "read_video", "upright", "write_video"]
