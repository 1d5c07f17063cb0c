"""Every verb answers --help; user errors are one line and exit 2."""
import json
import os
from pathlib import Path

import pytest

from app.cli import main

VERBS = ["body", "body inspect", "body bake-default", "motion", "motion inspect", "motion convert",
         "motion listen", "send", "synth", "bench", "bench synth", "bench sampling"]


@pytest.mark.parametrize("verb", VERBS)
def test_every_verb_has_help(verb, capsys):
    with pytest.raises(SystemExit) as e:
        main(verb.split() + ["--help"])
    assert e.value.code == 0
    assert "usage: ngif" in capsys.readouterr().out


def test_bad_motion_file_is_one_line(tmp_path, capsys):
    bad = tmp_path / "broken.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0\n")
    assert main(["motion", "inspect", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ngif motion inspect: error:") and "broken.bvh:4" in err and "\n" not in err


def test_baking_the_default_body_never_replaces_the_shipped_one_unasked(tmp_path, capsys):
    """Run bare (with the bake extra), bake-default wrote over the body the bundled profiles were
    trained on; it needs --force for an existing --out."""
    assert main(["body", "bake-default"]) == 2
    assert "default_body.npz exists (the shipped default body" in capsys.readouterr().err
    (tmp_path / "b.npz").write_bytes(b"x")
    assert main(["body", "bake-default", "--out", str(tmp_path / "b.npz")]) == 2
    assert "b.npz exists: --force to replace it" in capsys.readouterr().err


def test_missing_motion_file(tmp_path, capsys):
    assert main(["motion", "convert", str(tmp_path / "nope.npz"), "--out", str(tmp_path / "o.npz")]) == 2
    assert "no such file" in capsys.readouterr().err
    # a bundled motion's name mistyped said "unknown motion format ''"
    assert main(["motion", "inspect", "walkk"]) == 2
    assert "walkk: no such motion file (nor a bundled motion: default, cmu_12_01_walk)" in capsys.readouterr().err


def test_bundled_assets_by_name(capsys):
    """``default`` names the bundled body (as --subject default names the default subject); no argument too."""
    import json
    from runtime.body.model import DEFAULT_BODY_PATH
    assert main(["body", "inspect", "default", "--json"]) == 0
    named = json.loads(capsys.readouterr().out)
    assert main(["body", "inspect", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == named and named["source"] == str(DEFAULT_BODY_PATH)
    assert main(["motion", "inspect", "default", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["convention"] == "cmu_mb"
    assert main(["body", "inspect", "nobody"]) == 2
    assert "nobody: no such body model file (nor a bundled body: default)" in capsys.readouterr().err


def _overstated_bvh(path):
    """The bundled walk's hierarchy, ``Frames: 99999999`` and five lines of data."""
    from runtime.poses.model_assets import DEFAULT_MOTION_PATH
    lines = DEFAULT_MOTION_PATH.read_text().splitlines()
    m = lines.index("MOTION")
    path.write_text("\n".join(lines[:m + 1] + ["Frames: 99999999", lines[m + 2]] + lines[m + 3:m + 8]) + "\n")
    return path


def _broken_inputs(tmp_path):
    """(argv, text the one-line error must contain) for a broken input to every verb that reads one."""
    import numpy as np
    over = _overstated_bvh(tmp_path / "over.bvh")
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 not really a zip")
    (tmp_path / "cut.pkl").write_bytes(b"\x80\x02}q\x00(X\x01\x00")
    (tmp_path / "map.json").write_bytes(b'{"Hips": "\xff"}')
    scans = tmp_path / "ds" / "scans"
    scans.mkdir(parents=True)
    (scans / "000.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99999999\n"
                                    b"property float x\nproperty float y\nproperty float z\nend_header\n")
    np.savez(scans / "000.npz", pose=np.zeros(72), trans=np.zeros(3))
    out = str(tmp_path / "o.npz")
    return [
        (["motion", "inspect", str(over)], "over.bvh: truncated: 'Frames: 99999999' but the file ends after 5 frames"),
        (["motion", "convert", str(over), "--out", out], "over.bvh: truncated"),
        (["motion", "inspect", str(tmp_path / "bad.npz")], "bad.npz: not a readable .npz"),
        (["motion", "convert", "default", "--out", "/dev/null/o.npz"], "/dev/null"),
        (["motion", "inspect", "default", "--joint-map", str(tmp_path / "map.json")], "map.json: not a readable JSON"),
        (["motion", "inspect", "default", "--body", str(tmp_path / "cut.pkl")], "cut.pkl: not a readable SMPL pickle"),
        (["body", "inspect", str(tmp_path / "cut.pkl")], "cut.pkl: not a readable SMPL pickle"),
        (["body", "inspect", str(tmp_path / "bad.npz")], "bad.npz: not a readable .npz"),
        (["send", str(over), "--to", "tcp://127.0.0.1:9"], "over.bvh: truncated"),
        (["send", "default", "--to", "udp://127.0.0.1:99999"], "udp://127.0.0.1:99999: port 99999: expected 0 to 65535"),
        (["motion", "listen", "vmc://127.0.0.1:70000", "--seconds", "0"], "vmc://127.0.0.1:70000: port 70000: expected 0 to 65535"),
        (["synth", "--motion", str(over), "--out", str(tmp_path / "syn")], "over.bvh: truncated"),
        (["bench", "sampling", str(tmp_path / "ds"), "--workers", "1"], "000.ply: the header promises 99999999 vertex"),
    ]


def test_runtime_bench_options_before_a_subcommand_are_refused(capsys):
    """``ngif bench --frames 2 runtime`` ran 12 frames: the subcommand's defaults won, silently."""
    assert main(["bench", "--frames", "2", "runtime", "--resolutions", "64"]) == 2
    assert "ngif bench runtime: error: --frames given before 'runtime': options go after" in capsys.readouterr().err
    assert main(["bench", "--resolutions", "64", "flood"]) == 2
    assert "--resolutions given before 'flood'" in capsys.readouterr().err
    assert main(["bench", "--json", "flood", "--seconds", "0.2"]) == 2  # printed text: the subcommand's --json won
    assert "--json given before 'flood'" in capsys.readouterr().err


def test_every_verb_reports_a_broken_input_in_one_line(tmp_path, capsys):
    for argv, expected in _broken_inputs(tmp_path):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        verb = " ".join(argv[:2]) if argv[0] in ("motion", "body", "bench") else argv[0]  # and its sub-verb
        assert err.startswith(f"ngif {verb}: error:") and expected in err and "\n" not in err, (argv, err)


@pytest.mark.parametrize("argv,says", [
    (["synth"], "ngif synth: error: --out is required"),
    (["synth", "--subject", "nobody", "--out", "{tmp}/s"], "ngif synth: error: --subject: no subject 'nobody'"),
    (["train"], "ngif train: error: --data and --out are required"),
    (["train", "--data", "{tmp}", "--shard", "abc"], "ngif train: error: --shard: expected K/N"),
    (["demo", "--size", "0x0", "--out", "{tmp}/d.mp4"], "ngif demo: error: --size"),
    (["bench", "fuzz", "--targets", "nosuch"], "ngif bench fuzz: error: --targets: unknown target"),
    (["motion", "convert", "default", "--out", "{tmp}/x.npz", "--fps", "0"], "argument --fps"),
    (["synth", "--start", "99999", "--out", "{tmp}/s"], "ngif synth: error: --start 99999: past the end of every motion"),
    (["synth", "--uneven", "5", "--out", "{tmp}/s"], "argument --uneven"),
    (["synth", "--spread", "0.9", "--out", "{tmp}/s"], "ngif synth: error: --spread: only random poses have a spread"),
    (["synth", "--random", "2", "--spread", "1.5", "--out", "{tmp}/s"], "argument --spread"),
    # before the scans were made (then refused, the scans left behind)
    (["synth", "--random", "1", "--frames", "1", "--out", "{tmp}/s", "--preview", "{tmp}/d.png"], "is a folder, not a file"),
    (["eval", "--data", "{tmp}", "--out", "/proc/e.json"], "ngif eval: error: /proc/e.json: cannot write in /proc"),
    (["eval", "--data", "{tmp}", "--preview", "{tmp}/f/e.png", "--mesh-dir", "/proc/m"], "/proc/m/mesh.ply: cannot make the folder /proc/m"),
    (["bench", "--plot", "/proc/p.png"], "ngif bench: error: /proc/p.png: cannot write in /proc"),
    (["bench", "synth", "--scans", "0"], "argument --scans"), (["bench", "fuzz", "--cases", "-1"], "argument --cases"),
    (["send", "default", "--fps", "0"], "argument --fps"), (["send", "default", "--frames", "0"], "argument --frames"),
    (["record", "--view", "nan", "--out", "{tmp}/v.mp4"], "ngif record: error: view 'nan': expected"),
    (["record", "--turns", "1e9", "--out", "{tmp}/v.mp4"], "argument --turns"),
    (["body", "inspect", "--preview", "{tmp}/b.png", "--frame", "-1"], "ngif body inspect: error: --frame -1:"),
    (["motion", "listen", "foo://x"], "foo://x: expected tcp://HOST:PORT, udp://HOST:PORT or vmc://HOST:PORT"),
    (["motion", "inspect", "{tmp}"], "a folder, not a motion file"),
    (["train", "--data", "{tmp}/f.txt", "--out", "{tmp}/q.ngif"], "f.txt: a file, not a dataset folder"),
    (["motion", "inspect", "{tmp}/m.npz", "--joint-map", "{tmp}/j.json"], "applies to BVH files only"),
])
def test_refusals_exit_2_and_name_the_verb(argv, says, tmp_path, capsys):
    """What cannot be done as asked exits 2 like a bad option (it exited 1), named by verb and sub-verb."""
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    import numpy as np
    (tmp_path / "f.txt").write_text("not a folder")
    (tmp_path / "d.png").mkdir()
    (tmp_path / "j.json").write_text("{}")
    np.savez(tmp_path / "m.npz", poses=np.zeros((2, 72)), trans=np.zeros((2, 3)), mocap_framerate=30.0)
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own refusals
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2 and says in err, (rc, err)
    assert not (tmp_path / "s").exists()  # a refused synth made nothing


def test_overstated_bvh_costs_its_five_lines_not_its_header(tmp_path):
    """The issue's file through the real command, in an interpreter limited to 1.5 GiB of address
    space: before, ``Frames: 99999999`` asked numpy for 44.7 GiB and died with a MemoryError traceback."""
    import resource
    import subprocess
    import sys
    over = _overstated_bvh(tmp_path / "over.bvh")

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (3 << 29, 3 << 29))

    code = "import sys; from app.cli import main; sys.exit(main(sys.argv[1:]))"
    r = subprocess.run([sys.executable, "-c", code, "motion", "convert", str(over), "--out", str(tmp_path / "o.npz")],
                       capture_output=True, text=True, preexec_fn=limit, env={"OMP_NUM_THREADS": "1"})
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert "over.bvh: truncated: 'Frames: 99999999' but the file ends after 5 frames" in r.stderr


@pytest.mark.parametrize("argv,flag", [
    (["demo", "--seconds", "-1"], "--seconds"), (["demo", "--resolution", "0"], "--resolution"),
    (["record", "--seconds", "1e9"], "--seconds"), (["record", "--threads", "-1"], "--threads"),
    (["preview", "--speed", "0"], "--speed"), (["preview", "--seconds", "nan"], "--seconds"),
    (["eval", "--data", "x", "--samples", "0"], "--samples"), (["eval", "--data", "x", "--resolution", "0"], "--resolution"),
    (["synth", "--frames", "0"], "--frames"), (["synth", "--spacing", "nan"], "--spacing/--resolution"),
    (["bench", "field", "--points", "0"], "--points"), (["bench", "--lipschitz", "nan"], "--lipschitz"),
    (["send", "--speed", "nan"], "--speed"), (["motion", "listen", "--seconds", "inf"], "--seconds"),
])
def test_numbers_out_of_range_are_refused_before_any_work(argv, flag, capsys):
    """Each of these once crashed, hung or ran for minutes; now argparse refuses them (exit 2)."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"argument {flag}: expected" in err and "Traceback" not in err


@pytest.mark.parametrize("argv", [
    ["body", "inspect", "--preview", "{victim}"], ["eval", "--data", "{tmp}", "--preview", "{victim}"],
    ["synth", "--subject", "default", "--out", "{tmp}/s", "--preview", "{victim}"],
    ["bench", "--frames", "1", "--plot", "{victim}"], ["bench", "runtime", "--plot", "{tmp}/plot.txt"],
])
def test_a_preview_or_plot_not_named_as_an_image_is_refused_and_touches_nothing(argv, tmp_path, capsys):
    """A new user's ``--preview walk.bvh`` replaced the motion file with a PNG (and ``--plot x.txt``
    raised matplotlib's traceback after the whole benchmark): refused by argparse before any work."""
    victim = tmp_path / "walk.bvh"
    victim.write_text("HIERARCHY")
    with pytest.raises(SystemExit) as e:
        main([a.format(tmp=tmp_path, victim=victim) for a in argv])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "expected an image file name ending in .png" in err and "Traceback" not in err
    assert victim.read_text() == "HIERARCHY" and not (tmp_path / "s").exists()


def test_an_output_under_a_file_or_on_a_device_is_refused_by_name(tmp_path, capsys):
    import os
    (tmp_path / "afile").write_text("keep")
    assert main(["motion", "convert", "default", "--out", str(tmp_path / "afile" / "x.npz")]) == 2
    assert "a file is in the way" in capsys.readouterr().err
    fifo = tmp_path / "pipe.npz"
    os.mkfifo(fifo)
    assert main(["motion", "convert", "default", "--out", str(fifo)]) == 2
    assert "not a regular file" in capsys.readouterr().err and not fifo.is_file()


def test_motion_convert_keeps_an_existing_file_without_force(tmp_path, capsys):
    """It replaced an existing --out silently (record, demo and export refuse without --force), and
    wrote npz data into any name given."""
    out = tmp_path / "c.npz"
    out.write_bytes(b"mine")
    assert main(["motion", "convert", "default", "--out", str(out)]) == 2
    assert f"{out} exists (--force to overwrite, or --out elsewhere)" in capsys.readouterr().err and out.read_bytes() == b"mine"
    assert main(["motion", "convert", "default", "--out", str(out), "--force"]) == 0 and out.stat().st_size > 1000
    assert main(["motion", "convert", "default", "--out", str(tmp_path / "c.txt")]) == 2
    assert "expected a .npz file" in capsys.readouterr().err and not (tmp_path / "c.txt").exists()


def test_sending_to_a_udp_port_nobody_listens_on_is_one_line(capsys):
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # a port just freed: nobody listens there
    # refused at the first datagram: nobody was ever there, an error (2) as a refused TCP connection, with the way on
    assert main(["send", "default", "--to", f"udp://127.0.0.1:{port}", "--frames", "50", "--speed", "0"]) == 2
    err = capsys.readouterr().err
    assert "ngif send: error: nobody is listening at" in err and "--loop to wait" in err and "Traceback" not in err


def test_bench_synth_names_the_subjects(capsys):
    with pytest.raises(SystemExit) as e:
        main(["bench", "synth", "--subject", "nobody"])
    assert e.value.code == 2 and "choose from 'default'" in capsys.readouterr().err


ROOT = Path(__file__).resolve().parents[2]
_BLOCK_TRAIN = """
import sys, importlib.abc
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "trimesh", "igl", "safetensors", "onnx", "matplotlib", "threadpoolctl"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, Block())
from app.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_a_runtime_only_install_runs_the_benchmark_and_names_the_extra_elsewhere(tmp_path):
    """Without the train extra (pip install .), ``ngif bench`` died on ``import onnx`` (its matmul
    peak built its graph with onnx) and the training verbs with a traceback."""
    import subprocess
    import sys as _sys

    def run(*argv):
        return subprocess.run([_sys.executable, "-c", _BLOCK_TRAIN, *argv], capture_output=True, text=True,
                              timeout=240, cwd=str(tmp_path), env={**os.environ, "PYTHONPATH": str(ROOT)})
    r = run("bench", "--frames", "1", "--resolutions", "64", "--dense-frames", "0", "--cube-frames", "0",
            "--live-seconds", "0", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert out["matmul_peak_gflops"] > 0 and out["matmul_peak_graph"] == "weights as inputs"
    (tmp_path / "d").mkdir()
    for argv in (["eval", "--data", "d"], ["train", "--data", "d", "--out", "p.ngif"]):
        r = run(*argv)
        assert r.returncode == 2 and "needs the train extra" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_the_train_extra_modules_are_the_train_extra_of_pyproject():
    """``app.cli.TRAIN_EXTRA_MODULES`` names the packages of ``pyproject.toml``'s train extra: a
    package added there and not here would fail a runtime-only install with a traceback."""
    import re

    from app.cli import TRAIN_EXTRA_MODULES
    tomllib = pytest.importorskip("tomllib")  # Python 3.11 on
    extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["train"]
    packages = {re.split(r"[<>=!~\[; ]", req, maxsplit=1)[0].lower() for req in extra}
    assert set(TRAIN_EXTRA_MODULES.values()) == packages
