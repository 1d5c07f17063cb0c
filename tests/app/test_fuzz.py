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


def _fake(run):
    return fuzz_targets.Target(name="fake", reads="test", setup=lambda: {"seed": {"x.bin": b"0123456789"}},
                               mutate=lambda rnd, ctx: {"x.bin": bytes([rnd.randrange(256)])}, run=run)


def test_the_watchdog_counts_hangs_deaths_and_uncaught_errors(tmp_path, monkeypatch):
    import os
    import time

    def run(case, folder, ctx):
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

    monkeypatch.setitem(fuzz_targets.TARGETS, "fake", _fake(run))
    rep = fuzz_target("fake", 30, timeout=1.0, save=tmp_path)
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
    with pytest.raises(SystemExit, match="unknown target 'nope'"):
        main(["bench", "fuzz", "--targets", "nope"])
