"""The live preview window under Xvfb: it draws the subject, keys change what it shows, a lost
source shows in the HUD, and it closes cleanly while a socket peer is still connected."""
import json
import os
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from runtime.poses import open_motion
from runtime.poses.model_assets import DEFAULT_MOTION_PATH


@pytest.fixture(scope="module")
def xvfb():
    exe = shutil.which("Xvfb")
    if exe is None:
        pytest.fail("Xvfb is missing (scripts/setup.sh installs it: apt-get install xvfb)")
    for n in range(91, 120):
        if not Path(f"/tmp/.X{n}-lock").exists() and not Path(f"/tmp/.X11-unix/X{n}").exists():
            break
    proc = subprocess.Popen([exe, f":{n}", "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 10
    while not Path(f"/tmp/.X11-unix/X{n}").exists():
        if time.monotonic() > deadline or proc.poll() is not None:
            proc.kill()
            pytest.fail(f"Xvfb :{n} did not start")
        time.sleep(0.05)
    old = os.environ.get("DISPLAY")
    os.environ["DISPLAY"] = f":{n}"
    yield f":{n}"
    if old is None:
        os.environ.pop("DISPLAY", None)
    else:
        os.environ["DISPLAY"] = old
    proc.terminate()
    proc.wait(timeout=10)


@pytest.fixture(scope="module")
def producer_factory():
    from app.verbs.preview import make_producer_factory
    from runtime.profile import load_profile
    return make_producer_factory(load_profile("default"))


def _app(source, producer_factory, **kw):
    from app.window.preview import PreviewApp, PreviewConfig
    from runtime.profile import load_profile
    prof = load_profile("default")
    cfg = PreviewConfig(size=kw.pop("size", (320, 240)), resolution=kw.pop("resolution", 48), vsync=False, max_fps=0,
                        follow=False, **kw)
    app = PreviewApp(source, producer_factory, cfg, parents=prof.parents, source_label="test")
    app.rest_joints = prof.rest_joints
    return app


def _until(app, cond, timeout=30.0):
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout, "timed out waiting"
        app.step()


def _draw(app):
    """Redraw and read the window back, with the HUD's panel blanked (its figures change by themselves)."""
    app._dirty = True
    app.step()
    img = app.read_pixels()
    h, w = app._hud[1].shape[:2]
    img[: h + 12, : w + 12] = (214, 217, 222)  # the background colour
    return img


def _subject(img, bg=(0.84, 0.85, 0.87)):
    """Pixels of the subject: far from the background colour (the ground is grey too, so compare
    against both the background and the ground's range)."""
    d = np.abs(img.astype(float) - np.array(bg) * 255).max(axis=2)
    return d > 40


def _ngif_threads():
    return [t.name for t in threading.enumerate() if t.name.startswith("ngif")]


def test_window_draws_and_keys_change_what_it_shows(xvfb, producer_factory):
    from runtime.stream import SequencePlayer
    player = SequencePlayer(open_motion(DEFAULT_MOTION_PATH), loop=True).start()
    app = _app(player, producer_factory)
    try:
        _until(app, lambda: app._last_result is not None)
        app.press("SPACE")  # pause: the same pose from here on
        assert not player.playing
        time.sleep(0.1)  # the player's thread may still offer the frame at the paused position
        idx, last = player.index, player.latest_arrival().seq
        # wait until the mesh of the paused pose is the one drawn
        _until(app, lambda: app._last_result.arrival == last)
        base = _draw(app)
        fg = _subject(base)
        assert fg[40:, 100:220].mean() > 0.05, "the subject is drawn in the middle of the window"
        time.sleep(0.3)
        assert player.index == idx and np.array_equal(_draw(app), base), "paused: nothing moves"
        app.press("W")
        wire = _draw(app)
        changed = (np.abs(wire.astype(int) - base).max(axis=2) > 8)
        assert changed.sum() > 150 and changed[fg].mean() > 0.1, f"wireframe changes the subject ({changed.sum()} px)"
        app.press("W")
        assert np.abs(_draw(app).astype(int) - base).max() <= 2, "wireframe off again"
        app.press("N")
        geo = _draw(app)
        changed = (np.abs(geo.astype(int) - base).max(axis=2) > 3)
        assert changed.sum() > 150 and changed[fg].mean() > 0.1, f"normals shade differently ({changed.sum()} px)"
        app.press("N")
        app.press("RIGHT")  # one frame on (the player's thread offers it)
        _until(app, lambda: player.index == (idx + 1) % player.seq.num_frames, timeout=5)
        assert not player.playing
        app.press("H")
        assert app.show_help and np.abs(_draw(app).astype(int) - base).max(axis=2).mean() > 3
    finally:
        app.close()
    assert _ngif_threads() == []


def test_the_figures_panel_is_compact_in_a_small_window_and_key_i_cycles_it(xvfb, producer_factory):
    """In a small window the full panel covered the subject's head: auto shows two lines there,
    the full panel from 1100 pixels on; I cycles full, compact, hidden."""
    from runtime.stream import SequencePlayer
    sizes = {}
    for size in ((480, 270), (1100, 620)):
        player = SequencePlayer(open_motion(DEFAULT_MOTION_PATH), loop=True).start()
        app = _app(player, producer_factory, size=size)
        try:
            _until(app, lambda: app._last_result is not None)
            app.press("SPACE")
            _draw(app)
            shown = app.hud_shown
            sizes[shown] = app._hud[1].shape[:2]
            assert shown == ("compact" if size[0] < 1100 else "full")
            if size[0] < 1100:
                h, w = sizes["compact"]
                assert w <= size[0] / 2 - 20, "the compact panel keeps off the middle of the small window"
                app.press("I")
                assert app.hud_shown == "off"
                img = app.read_pixels() if _draw(app) is not None else None
                corner = img[14:h, 14:min(w, 120)].astype(int)
                assert np.abs(corner - np.array([214, 217, 222])).max() < 30, "hidden: no panel in the corner"
                app.press("I")
                assert app.hud_shown == "full"
                _draw(app)
                full_h = app._hud[1].shape[0]
                assert full_h > 1.5 * h, "full has the stage times, latency and the normals' line as well"
                app.press("I")
                assert app.hud_shown == "compact"
        finally:
            app.close()
    assert sizes["full"][0] > sizes["compact"][0] and sizes["full"][1] > 2 * sizes["compact"][1]


def test_screenshot_and_recording_keys(xvfb, producer_factory, tmp_path):
    from runtime.stream import SequencePlayer
    player = SequencePlayer(open_motion(DEFAULT_MOTION_PATH), loop=True).start()
    app = _app(player, producer_factory, screenshot_dir=tmp_path)
    try:
        _until(app, lambda: app._last_result is not None)
        png = app.action_screenshot()
        import PIL.Image
        from unittest import mock

        def disk_full(self, fp, *a, **k):  # a few bytes written, then the disk is full
            fp.write(b"\x89PNG half")
            raise OSError(28, "No space left on device")
        with mock.patch.object(PIL.Image.Image, "save", disk_full):
            assert app.action_screenshot() is None  # said in the HUD; no truncated PNG left behind
        assert [p.name for p in tmp_path.iterdir()] == [png.name]
        app.press("R")
        t0 = time.monotonic()
        for _ in range(6):
            _draw(app)
        shown = time.monotonic() - t0
        app.press("R")
    finally:
        app.close()
    from PIL import Image
    assert Image.open(png).size == (320, 240)
    mp4 = sorted(tmp_path.glob("*.mp4"))
    assert len(mp4) == 1
    import imageio.v2 as iio2
    r = iio2.get_reader(str(mp4[0]))
    n = sum(1 for _ in r)
    r.close()
    assert 1 <= n <= shown * 30 + 2  # the redraws' time on screen at 30 fps, not one frame per redraw


def test_keys_beyond_their_range_and_a_minimised_screenshot_and_a_closing_recording_say_what_they_did(
        xvfb, producer_factory, tmp_path, capsys):
    """A review's findings: + at --speed 100 slowed playback to x16 (and - at 0.001 sped it up);
    P on a minimised window (a 0x0 framebuffer) raised PIL's "cannot write empty image" out of the
    key callback; a recording the window's close finished said "saved" only in the closing window's
    HUD; and the compact panel cut a live source's state after its address."""
    from unittest import mock
    from runtime.stream import SequencePlayer
    player = SequencePlayer(open_motion(DEFAULT_MOTION_PATH), loop=True, speed=100.0).start()
    app = _app(player, producer_factory, screenshot_dir=tmp_path)
    try:
        _until(app, lambda: app._last_result is not None)
        app.press("EQUAL")
        assert player.speed == 100.0
        app.press("MINUS")
        assert player.speed == 50.0
        player.set_speed(0.001)
        app.press("MINUS")
        assert player.speed == 0.001
        with mock.patch.object(app.glfw, "get_framebuffer_size", lambda w: (0, 0)):
            assert app.action_screenshot() is None
        assert "minimised" in app.messages[-1][1]
        app.press("R")
        _draw(app)
    finally:
        app.close()
    assert "ngif preview: saved " in capsys.readouterr().err and len(list(tmp_path.glob("*.mp4"))) == 1
    from runtime.poses.live import LiveSource
    live = mock.MagicMock(spec=LiveSource)
    live.latest_arrival.return_value = None
    app2 = _status_only_app(live, "vmc://192.168.100.200:39540")
    assert app2._source_status({"source": {"dropped": 3}}, short=True) == "waiting for poses"
    assert app2._source_status({"source": {"dropped": 3}}).startswith("vmc://192.168.100.200:39540: waiting")
    import time
    from runtime.poses.frame import PoseFrame
    from runtime.poses.live import Arrival
    live.latest_arrival.return_value = Arrival(PoseFrame(pose=np.zeros(72), trans=np.zeros(3), t=0.0), 1, time.monotonic())
    two = {"source": {"received": 9, "dropped": 0, "senders": 2}}
    assert app2._source_status(two, short=True) == "live: 9 in, 0 dropped, 2 senders!"
    assert app2._source_status(two).endswith("2 senders at once: send from one")
    assert "senders" not in app2._source_status({"source": {"received": 9, "dropped": 0, "senders": 1}})


def _status_only_app(source, label):
    """A PreviewApp's status line without its window (the method reads the source, label and config)."""
    from app.window.preview import PreviewApp, PreviewConfig
    app = PreviewApp.__new__(PreviewApp)
    app.source, app.source_label, app.cfg = source, label, PreviewConfig()
    return app


def test_a_recording_plays_at_the_speed_it_was_shown(xvfb, producer_factory, tmp_path):
    """A window redrawing 10 times a second wrote 10 frames a second into a 30 fps video: it
    played 3x fast. Each redraw now covers the video frames its time on screen does."""
    from runtime.stream import SequencePlayer
    player = SequencePlayer(open_motion(DEFAULT_MOTION_PATH), loop=True).start()
    app = _app(player, producer_factory, screenshot_dir=tmp_path)
    try:
        _until(app, lambda: app._last_result is not None)
        app.press("R")
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.5:
            app._dirty = True
            app.step()
            time.sleep(0.1)  # about 10 redraws a second
        app.press("R")
        shown = time.monotonic() - t0
    finally:
        app.close()
    import imageio.v2 as iio2
    r = iio2.get_reader(str(next(tmp_path.glob("*.mp4"))))
    n = sum(1 for _ in r)
    r.close()
    assert abs(n / 30 - shown) < 0.25, (n, shown)


def test_a_bad_out_dir_is_refused_before_the_window_opens(tmp_path, capsys):
    """P with --out-dir under a file closed the whole preview."""
    from app.cli import main
    (tmp_path / "afile").write_text("")
    assert main(["preview", "--out-dir", str(tmp_path / "afile" / "shots"), "--seconds", "1"]) == 2
    assert "--out-dir" in capsys.readouterr().err


def test_lost_source_and_clean_close_with_a_peer_connected(xvfb, producer_factory):
    from runtime.poses.socket_source import SocketConfig, SocketPoseSource
    src = SocketPoseSource(SocketConfig("tcp://127.0.0.1:0")).start()
    host, port = src.address
    app = _app(src, producer_factory, lost_after=1.0)
    peer = socket.create_connection((host, port), timeout=5)
    seq = open_motion(DEFAULT_MOTION_PATH)
    try:
        assert "waiting for poses" in app._source_status(app.loop.stats())
        for i in range(5):
            msg = {"pose": seq.poses[i * 10].tolist(), "trans": seq.trans[i * 10].tolist(), "t": i / 30}
            peer.sendall((json.dumps(msg) + "\n").encode())
        _until(app, lambda: app._last_result is not None)
        peer.sendall((json.dumps({"pose": seq.poses[60].tolist(), "t": 1.0}) + "\n").encode())
        _until(app, lambda: app.source.latest() is not None and app.source.latest().t == 1.0, timeout=5)
        assert "live" in app._source_status(app.loop.stats())
        time.sleep(1.3)  # the peer stays connected but sends nothing
        status = app._source_status(app.loop.stats())
        assert "LOST" in status, status
        assert app.step()  # the window keeps going with the last mesh
        t0 = time.monotonic()
        app.close()  # the peer is still connected
        assert time.monotonic() - t0 < 5
    finally:
        app.close()
    assert _ngif_threads() == []
    # the listening socket is released: the same port can be bound again
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind((host, port))
    s.close()
    peer.settimeout(5)
    assert peer.recv(1) == b""  # the server side closed the connection
    peer.close()


def test_preview_command_reports_its_rates(xvfb, capsys):
    from app.cli import main
    assert main(["preview", "--seconds", "3", "--size", "320x240", "--resolution", "64", "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["size"] == [320, 240] and st["meshes"] >= 1 and st["draws_per_s"] > 0 and st["draw_ms_mean"] > 0
    assert set(st["stages_ms"]) >= {"field", "grid", "mesh", "normals"}
    assert _ngif_threads() == []


def test_the_demo_window_closes_after_its_seconds_and_reports(xvfb, capsys):
    """With a display ``ngif demo --seconds 2 --json`` ran until killed and printed nothing (the
    window ignored --seconds and --json, which only the video took)."""
    from app.cli import main
    assert main(["demo", "--seconds", "2", "--resolution", "32", "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["meshes"] >= 1 and st["draws_per_s"] > 0
    assert _ngif_threads() == []


def test_a_files_motion_keeps_the_ground_where_the_feet_stand(xvfb):
    """For a file's motion the ground stays under the body's soles over the whole motion (it was
    under each frame's lowest vertex, so a jump carried it up with the feet); a live source, whose
    motion is not known ahead, keeps it under each mesh."""
    from app.verbs.preview import open_preview
    from app.window.preview import PreviewConfig
    from runtime.profile import load_profile
    from runtime.stream import SequencePlayer
    seq = open_motion(DEFAULT_MOTION_PATH)
    seq.trans[:, 1] += 0.5  # the whole walk half a metre up: the ground goes up with it
    player = SequencePlayer(seq, loop=True).start()
    app = open_preview(load_profile("default"), player, "walk", PreviewConfig(size=(320, 240), resolution=48))
    try:
        _until(app, lambda: app._last_result is not None)
        lowest = float(app._last_result.mesh.vertices[:, 1].min())
        assert app.ground is not None and 0.45 < app.ground < 0.53, app.ground
        from app.record import ground_under
        assert app._scene(app._last_result).ground == ground_under(app.ground, lowest)
        app.ground = None
        assert app._scene(app._last_result).ground is None  # the renderer's default: under the mesh
    finally:
        app.close()
    assert _ngif_threads() == []


@pytest.mark.parametrize("redraws", [6.0, 60.0])
def test_the_follow_camera_keeps_a_jogging_subject_in_view_at_any_redraw_rate(redraws):
    """The follow camera moved a fifth of the way to the subject each redraw: at 6-8 redraws a
    second (128 cells on two cores) a subject at 3 m/s trailed the view's centre by 2.2 m and left
    the window (a review's finding). Smoothed by elapsed time, it trails by at most about 0.45 m at any
    rate."""
    from app.window.preview import follow_target
    dt, target = 1.0 / redraws, np.zeros(3)
    for k in range(int(3 * redraws)):  # 3 s at 3 m/s along x
        target = follow_target(target, np.array([3.0 * (k + 1) * dt, 0.0, 0.0]), dt)
    lag = 9.0 - target[0]
    assert 0.0 < lag < 0.6 and abs(target[1]) < 1e-12, lag  # (a fifth a redraw: 2 m at 6 a second)
    assert np.allclose(follow_target(target, target + 1.0, 0.0), target)  # no time, no move
