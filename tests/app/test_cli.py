"""Every verb answers --help; user errors are one line and exit 2."""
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
    assert err.startswith("ngif motion: error:") and "broken.bvh:4" in err and "\n" not in err


def test_missing_motion_file(tmp_path, capsys):
    assert main(["motion", "convert", str(tmp_path / "nope.npz"), "--out", str(tmp_path / "o.npz")]) == 2
    assert "no such file" in capsys.readouterr().err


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
