"""H.264 video files: :class:`VideoWriter` hands frames to ffmpeg (the imageio-ffmpeg binary) under a
hidden temporary name beside the output, which is renamed to the output when the writer closes. An
interrupted or failed recording closes ffmpeg normally, so the file it leaves holds the frames
written so far and plays; with no frame written nothing is left. ``ngif record`` and the preview
window's screen recorder write with it."""
from __future__ import annotations

import math
import os
import subprocess
import tempfile
import time
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from runtime.fileio import check_writable

VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".mkv")
"""Containers ffmpeg picks from the output's name, all holding H.264."""


class VideoWriteError(RuntimeError):
    """ffmpeg could not write the video (a full disk, its folder removed): names the file."""


class RecordError(ValueError):
    """A recording the options do not allow (a bad size, an output that exists without ``force``...)."""


X264_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow",
                "placebo")
"""libx264's speed/size presets, fastest first."""


def partial_path(path: str | Path) -> Path:
    """Where a video is written until it is finished: ``dir/.NAME.part.SUFFIX`` (hidden, and with the
    real suffix, since ffmpeg picks the container from it)."""
    path = Path(path)
    return path.with_name(f".{path.stem}.part{path.suffix}")


class VideoWriter:
    """H.264 (libx264), yuv420p, through the ffmpeg of imageio-ffmpeg, written atomically.

    >>> with VideoWriter("out.mp4", fps=30) as w:     # refuses an existing file unless force=True
    ...     for rgb in images:                          # (H, W, 3) uint8, all the same even size
    ...         w.append(rgb)
    >>> w.path, w.frames, w.partial                     # (None, 0, False) when no frame came

    The frames go to :func:`partial_path` while recording; :meth:`close` lets ffmpeg finish the file
    and renames it to ``path``. Leaving the ``with`` block by an exception (Ctrl-C included) closes it
    the same way but marks it ``partial``: what was written is kept, playable (beside a file that
    was at ``path``, as ``NAME.partial.SUFFIX``, instead of over it). :meth:`discard` closes
    and deletes it instead. ffmpeg runs in its own process group, so a Ctrl-C reaches Python only and
    ffmpeg still writes the file's index.
    """

    def __init__(self, path: str | Path, fps: float, *, force: bool = False, crf: int = 18,
                 preset: str = "medium", codec: str = "libx264", pixelformat: str = "yuv420p") -> None:
        self.final_path = Path(path)
        if self.final_path.suffix.lower() not in VIDEO_SUFFIXES:
            raise RecordError(f"{self.final_path}: the video needs one of the suffixes {', '.join(VIDEO_SUFFIXES)}")
        if not (math.isfinite(fps) and fps > 0):
            raise RecordError(f"fps must be positive, got {fps}")
        if not 0 <= int(crf) <= 51:
            raise RecordError(f"crf must be in 0..51 (lower is better), got {crf}")
        if codec == "libx264" and preset not in X264_PRESETS:
            raise RecordError(f"preset {preset!r}: expected one of {', '.join(X264_PRESETS)}")
        if self.final_path.exists() and not force:
            raise RecordError(f"{self.final_path} exists (--force to overwrite, or --out elsewhere)")
        # now, not after the rendering; a symbolic link is written through (its target gets the video)
        self.final_path = Path(check_writable(self.final_path, make_folder=True) or self.final_path)
        self.fps, self.crf, self.preset, self.codec, self.pixelformat = float(fps), int(crf), preset, codec, pixelformat
        self.temp_path = partial_path(self.final_path)
        self.replaces = self.final_path.exists()
        """A file is there (``force``): a recording stopped short is kept beside it, not over it."""
        self.frames = 0
        """Frames handed to ffmpeg."""
        self.size: tuple[int, int] | None = None
        """(width, height), fixed by the first frame."""
        self.partial = False
        """The file kept holds less than was meant: closed by an exception or ``close(partial=True)``."""
        self.path: Path | None = None
        """The finished file once closed (None while recording, and when no frame was written)."""
        self.closed = False
        self.finalize_ms = 0.0
        """How long ffmpeg took to finish the file at close."""
        self._proc: subprocess.Popen | None = None
        self._log = None

    # -- writing -------------------------------------------------------------------------------

    def _start(self, width: int, height: int) -> None:
        import imageio_ffmpeg
        if width % 2 or height % 2:
            raise RecordError(f"frame size {width}x{height}: width and height must be even for {self.pixelformat} "
                              f"(try {width + width % 2}x{height + height % 2})")
        self.final_path.parent.mkdir(parents=True, exist_ok=True)
        rate = Fraction(self.fps).limit_denominator(1001)  # NTSC's 30000/1001 exactly
        if abs(float(rate) - self.fps) > 1e-4 * self.fps:  # a slow rate (under 0.0005 fps it rounded to 0)
            rate = Fraction(self.fps).limit_denominator(10 ** 6)
        cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-hide_banner", "-loglevel", "error", "-nostats",
               "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{height}", "-r", str(rate), "-i", "-",
               "-an", "-c:v", self.codec, "-pix_fmt", self.pixelformat]
        if self.codec == "libx264":
            cmd += ["-crf", str(self.crf), "-preset", self.preset]
        if self.temp_path.suffix.lower() in (".mp4", ".mov", ".m4v"):
            cmd += ["-movflags", "+faststart"]
        cmd.append(str(self.temp_path))
        self._log = tempfile.TemporaryFile()
        kw: dict[str, Any] = {}
        if os.name == "posix":
            kw["start_new_session"] = True  # Ctrl-C goes to us, not ffmpeg: we close it properly
        else:  # pragma: no cover
            kw["creationflags"] = subprocess.CREATE_NEW_PROCESS_GROUP
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=self._log, **kw)
        self.size = (width, height)

    def append(self, rgb: np.ndarray) -> None:
        """Add one frame: (H, W, 3) uint8, top row first."""
        if self.closed:
            raise RuntimeError("the video writer is closed")
        a = np.asarray(rgb)
        if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
            raise ValueError(f"a frame must be (H, W, 3) uint8, got {a.shape} {a.dtype}")
        h, w = a.shape[:2]
        if self._proc is None:
            self._start(w, h)
        elif (w, h) != self.size:
            raise ValueError(f"frame size {w}x{h} differs from the video's {self.size[0]}x{self.size[1]}")
        try:
            self._proc.stdin.write(np.ascontiguousarray(a).tobytes())
        except (BrokenPipeError, OSError) as e:
            raise VideoWriteError(f"{self.final_path}: ffmpeg stopped taking frames: {self._ffmpeg_log() or e}") from e
        self.frames += 1

    # -- finishing -----------------------------------------------------------------------------

    def _ffmpeg_log(self) -> str:
        if self._log is None:
            return ""
        try:
            self._log.seek(0)
            return self._log.read().decode("utf-8", "replace").strip()
        except (OSError, ValueError):
            return ""

    def _finish_ffmpeg(self) -> int:
        """Close ffmpeg's input and wait for it to write the file (a Ctrl-C meanwhile is held back
        until it has, within reason); its exit status."""
        p = self._proc
        interrupted = False
        try:
            p.stdin.close()
        except (BrokenPipeError, OSError):
            pass
        deadline = time.monotonic() + 60.0
        while True:
            try:
                rc = p.wait(timeout=max(0.1, deadline - time.monotonic()))
                break
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                rc = -9
                break
            except KeyboardInterrupt:  # a second Ctrl-C while ffmpeg writes the index: let it finish
                if interrupted:
                    p.kill()
                    p.wait()
                    rc = -9
                    break
                interrupted = True
                deadline = min(deadline, time.monotonic() + 10.0)
        if interrupted:
            self.partial = True
            self._pending_interrupt = True
        return rc

    def close(self, partial: bool = False) -> Path | None:
        """Let ffmpeg finish the file and rename it to the output; returns the output, or None when no
        frame was written (nothing is left then). ``partial``: the recording stopped short."""
        if self.closed:
            return self.path
        self.closed = True
        self._pending_interrupt = False
        try:
            if self._proc is None:
                return None
            t = time.perf_counter()
            rc = self._finish_ffmpeg()
            self.finalize_ms = (time.perf_counter() - t) * 1e3
            if rc != 0 or self.frames == 0:
                _unlink(self.temp_path)
                if self.frames and rc != 0:
                    raise VideoWriteError(f"ffmpeg failed (exit status {rc}) writing {self.final_path}: "
                                       f"{self._ffmpeg_log() or 'no message'}")
                return None
            self.partial = self.partial or bool(partial)
            # a recording stopped short does not replace a finished video that was there (--force):
            # it is kept beside it, NAME.partial.SUFFIX
            target = self.final_path
            if self.partial and self.replaces:
                target = self.final_path.with_name(f"{self.final_path.stem}.partial{self.final_path.suffix}")
            os.replace(self.temp_path, target)
            self.path = target
            return self.path
        finally:
            if self._log is not None:
                self._log.close()
                self._log = None
            if self._pending_interrupt:
                raise KeyboardInterrupt

    def discard(self) -> None:
        """Stop and delete what was written (nothing is left at the output)."""
        if self.closed:
            return
        self.closed = True
        if self._proc is not None:
            try:
                self._proc.stdin.close()
            except (BrokenPipeError, OSError):
                pass
            self._proc.kill()
            self._proc.wait()
        _unlink(self.temp_path)
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        self.close(partial=exc_type is not None)
        return False

    def __del__(self) -> None:  # a writer dropped unclosed still leaves a playable file
        try:
            if not self.closed and self._proc is not None:
                self.close(partial=True)
        except Exception:
            pass


def _unlink(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass
