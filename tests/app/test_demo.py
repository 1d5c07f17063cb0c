"""``ngif demo``, the README's main job: without a display (or when no window opens) it records
a short turntable of the default subject walking and says where it is."""
import json
from pathlib import Path

import pytest

from app.cli import main


def _frames(path):
    import imageio.v2 as iio
    r = iio.get_reader(str(path))
    try:
        return [f for f in r]
    finally:
        r.close()


@pytest.mark.parametrize("display, give_out", [(None, True), (":4242", False), (":4242", True)],
                         ids=["no display", "a display no window opens on", "a display and --out"])
def test_demo_records_without_a_window(tmp_path, monkeypatch, capsys, display, give_out):
    """Without a display, or when no window opens, the demo is the video; so it is when --out asks
    for it, display or not (the window opened and --out went unwritten, saying nothing)."""
    import app.verbs.demo as demo
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if display is None:
        monkeypatch.delenv("DISPLAY", raising=False)
    else:
        monkeypatch.setenv("DISPLAY", display)  # nothing listens there: glfw cannot open a window
    tried = []
    real = demo._window
    monkeypatch.setattr(demo, "_window", lambda a: tried.append(1) or real(a))
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "demo.mp4"
    assert main(["demo", *(["--out", str(out)] if give_out else []), "--seconds", "0.5", "--resolution", "32",
                 "--size", "160x96", "--json"]) == 0
    assert tried == ([1] if display and not give_out else [])
    res = json.loads(capsys.readouterr().out)
    assert Path(res["out"]).resolve() == out.resolve() and out.exists() and not res["partial"]
    frames = _frames(out)
    assert len(frames) == 12 and frames[0].shape == (96, 160, 3)  # 0.5 s at 24 fps


def test_demo_refuses_to_overwrite(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    out = tmp_path / "demo.mp4"
    out.write_bytes(b"x")
    assert main(["demo", "--out", str(out)]) == 2
    assert f"ngif demo: error: {out} exists" in capsys.readouterr().err and out.read_bytes() == b"x"


def test_preview_without_a_display_says_so(monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["preview", "--seconds", "0.1"]) == 2
    assert "ngif preview: error: glfw could not" in capsys.readouterr().err
    import threading
    assert not [t for t in threading.enumerate() if t.name.startswith("ngif")]  # the player was closed
