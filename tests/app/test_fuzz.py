"""The fuzz harness: a small budget of every reader must give no crash and no hang; the
watchdog counts hangs, dead children and uncaught errors and keeps going."""
import json

import pytest

from app.fuzz import targets as fuzz_targets
from app.fuzz.harness import fuzz_target, replay, run_fuzz

pytest.importorskip("hypothesis")

CI_CASES = 250
"""Cases per reader in CI (the closing note of issue 7 reports 10,000)."""


@pytest.mark.timeout(300)
def test_every_reader_survives_a_small_fuzz_budget(tmp_path):
    res = run_fuzz(list(fuzz_targets.TARGETS), CI_CASES, seed=7, save=tmp_path)
    bad = {n: (r["crashes"], r["hangs"], r["failures"][:3]) for n, r in res["targets"].items()
           if r["crashes"] or r["hangs"]}
    errors = {f: (tmp_path / f / "error.txt").read_text()[-600:] for v in bad.values() for f in v[2]}
    assert res["ok"], (bad, errors)
    for name, r in res["targets"].items():
        assert r["cases"] == CI_CASES and r["accepted"] + r["clear"] == CI_CASES, name
        assert r["accepted"] > 0 and r["clear"] > 0, name  # mutations both keep and break the input
        assert r["truncations"] >= min(r["seed_bytes"], CI_CASES // 2) - 1, name


def test_the_watchdog_counts_hangs_deaths_and_uncaught_errors(tmp_path):
    # The fake target lives in a module of its own: children come from a fork server and look
    # their target up by name.
    rep = fuzz_target("tests.app.fuzz_fake:fake", 30, timeout=1.0, save=tmp_path)
    assert rep.cases == 30 and rep.hangs == 1 and rep.crashes == 4 and rep.clear == 2 and rep.truncations == 10
    kinds = sorted(p.name.split("-")[0] for p in (tmp_path / "fake").iterdir())
    assert kinds == ["crash"] * 4 + ["hang"]
    died = next(p for p in (tmp_path / "fake").iterdir() if "died" in (p / "error.txt").read_text())
    assert (died / "case" / "x.bin").read_bytes() == b"0123"
    outcome, detail = replay(next(p for p in (tmp_path / "fake").iterdir()
                                  if "IndexError" in (p / "error.txt").read_text()))
    assert outcome == "crash" and "IndexError: a bug of ours" in detail


def test_bench_fuzz_command(tmp_path, capsys):
    from app.cli import main
    assert main(["bench", "fuzz", "--cases", "20", "--targets", "native_json,bvh", "--json",
                 "--save", str(tmp_path)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["ok"] and set(res["targets"]) == {"native_json", "bvh"} and res["total"]["cases"] == 40
    assert main(["bench", "fuzz", "--targets", "nope"]) == 2
    assert "ngif bench fuzz: error: --targets: unknown target 'nope'" in capsys.readouterr().err


def test_children_do_not_inherit_this_process_openmp_pool():
    """After torch ran a parallel op here (as in a test session, or after training), a forked
    child's first parallel call in onnxruntime/torch deadlocks; children must not come from us."""
    torch = pytest.importorskip("torch")
    a = torch.randn(256, 256)
    (a @ a).sum().item()
    rep = fuzz_target("profile", 6, seed=3, timeout=5.0)
    assert rep.cases == 6 and rep.hangs == 0 and rep.crashes == 0, rep.failures
