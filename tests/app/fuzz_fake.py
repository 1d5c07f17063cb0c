"""A fuzz target with a known answer for the harness's watchdog test: one seed of 10 bytes, whose
truncations hang (3 bytes), kill the child (4), raise a bug of ours (5), a MemoryError dressed as
a clear error (6), a clear-looking error naming no file (7); longer cases are refused clearly."""
import os
import time

from app.fuzz.targets import Target


def _run(case, folder, ctx):
    data = case["x.bin"]
    if data == b"012":
        time.sleep(60)  # a hang
    if data == b"0123":
        os._exit(3)  # the child dies
    if data == b"01234":
        raise IndexError("a bug of ours")
    if data == b"012345":
        try:
            raise MemoryError
        except MemoryError:
            raise ValueError(f"{folder}/x.bin: too big") from None  # clear-looking, but a MemoryError
    if data == b"0123456":
        from runtime.poses.frame import PoseSourceError
        raise PoseSourceError("an error naming no file")
    if data[:1] == b"0" and len(data) > 7:
        from runtime.poses.frame import PoseSourceError
        raise PoseSourceError(f"{folder}/x.bin: refused")
    return "accepted"


fake = Target(name="fake", reads="test", setup=lambda: {"seed": {"x.bin": b"0123456789"}},
              mutate=lambda rnd, ctx: {"x.bin": bytes([rnd.randrange(256)])}, run=_run)
