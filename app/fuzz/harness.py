"""Runs the fuzz targets with a case budget, each in a watched child process, and reports.

Per target, a child process (memory-limited: its address space may grow by ``memory_mb``)
first cuts the seed at evenly spread bytes (every byte when the budget allows), then runs
hypothesis-steered mutations for the rest of the budget. Before each case it sends the case to
the parent; a case that takes longer than ``timeout`` is a hang: the parent kills the child,
keeps the case and starts a new child for the remaining budget. Every case is one of

- accepted: the reader returned;
- clear: it raised one of the errors the CLI reports in one line (``app.cli``), naming the
  case's file (or, for live decoders, dropped the message with a reason naming the peer);
- crash: anything else (another exception, an error that names no file, a MemoryError behind
  a clear error, a child that died);
- hang: over ``timeout`` seconds.

Crashes and hangs are saved (the case's files, ``error.txt``, ``target.txt``) so
``ngif bench fuzz --replay DIR`` runs them again.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import random
import resource
import shutil
import tempfile
import time
import traceback
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

SWEEP_SHARE = 0.5
"""Share of the budget spent on truncations (at most; a short seed needs fewer)."""
SETUP_TIMEOUT = 120.0
"""Seconds a child may take to make its seeds before its first case."""


@dataclass
class TargetReport:
    """What fuzzing one reader found."""

    target: str
    """Target name (``app.fuzz.targets.TARGETS``)."""
    cases: int = 0
    """Cases run."""
    accepted: int = 0
    """Inputs the reader took."""
    clear: int = 0
    """Inputs refused with a one-line error naming the file (or a drop naming the peer)."""
    crashes: int = 0
    """Uncaught exceptions, errors naming no file, MemoryErrors, dead children."""
    hangs: int = 0
    """Cases over the timeout."""
    truncations: int = 0
    """Of the cases, the seed cut short at one byte each."""
    seed_bytes: int = 0
    """Size of the seed (all its files)."""
    peak_rss_mb: float = 0.0
    """Largest resident set of a child running this target (the forked interpreter with numpy,
    trimesh and hypothesis is most of it)."""
    case_peak_mb: float = 0.0
    """The most memory one case took beyond what was resident before it (the reader's peak)."""
    seconds: float = 0.0
    """Wall time of the target."""
    failures: list[str] = field(default_factory=list)
    """Folders of the saved crashing or hanging cases."""


def _user_errors() -> tuple[type[BaseException], ...]:
    from app.cli import _user_errors as errors
    return errors()


def _chain(e: BaseException):
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        yield e
        e = e.__cause__ or e.__context__


def classify(target, case: dict[str, bytes], folder: Path, ctx: dict[str, Any], errors) -> tuple[str, str]:
    """(outcome, detail) of one case; the reader runs here."""
    try:
        return target.run(case, folder, ctx), ""
    except errors as e:
        if any(isinstance(x, MemoryError) for x in _chain(e)):
            return "crash", "a MemoryError behind a clear error (unbounded allocation):\n" + traceback.format_exc()
        if target.live or str(folder) in str(e):
            return "clear", ""
        return "crash", f"a one-line error that names no file of the case: {e}"
    except Exception:
        return "crash", traceback.format_exc()


def _rss_kb(pid: int | str = "self", key: str = "VmRSS") -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _reset_peak() -> int:
    """Reset this process's peak resident set (VmHWM) to its current one, which is returned (kB)."""
    rss = _rss_kb()
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:  # not Linux, or not allowed: the peak then only grows
        pass
    return rss


def _limit_memory(memory_mb: int) -> None:
    vm = _rss_kb("self", "VmSize") * 1024
    limit = vm + memory_mb * (1 << 20)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


def _child(name: str, start: int, cases: int, seed: int, memory_mb: int, conn) -> None:
    """Runs cases ``start``..``cases`` of target ``name``, telling the parent about each."""
    warnings.simplefilter("ignore")  # numeric warnings on garbage input are not crashes
    import logging
    logging.disable(logging.CRITICAL)
    from app.fuzz.targets import resolve, truncated_cases, write_case
    target, errors = resolve(name), _user_errors()
    ctx = target.setup()
    sweep = truncated_cases(ctx["seed"], int(cases * SWEEP_SHARE))
    conn.send(("ready", len(sweep), sum(len(v) for v in ctx["seed"].values())))
    _limit_memory(memory_mb)
    work = Path(tempfile.mkdtemp(prefix=f"ngif-fuzz-{name}-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None))
    index = start

    def one(case: dict[str, bytes]) -> None:
        nonlocal index
        folder = work / f"c{index}"
        conn.send(("case", index, case))
        write_case(case, folder)
        before = _reset_peak()
        outcome, detail = classify(target, case, folder, ctx, errors)
        grew = _rss_kb("self", "VmHWM") - before
        shutil.rmtree(folder, ignore_errors=True)
        conn.send(("done", index, outcome, detail, grew))
        index += 1

    try:
        while index < min(len(sweep), cases):
            one(sweep[index])
        rounds = 0
        while index < cases and rounds < 20:  # hypothesis may stop a round early; start another
            _hypothesis_round(target, ctx, one, cases - index, seed * 1000 + start + rounds, lambda: index >= cases)
            rounds += 1
        rnd = random.Random(seed)
        while index < cases:  # what hypothesis left, with a plain seeded random source
            one(target.mutate(rnd, ctx))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    conn.send(("end", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss))


def _hypothesis_round(target, ctx, one, budget: int, seed: int, full) -> None:
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hseed
    from hypothesis import strategies as st

    @hseed(seed)
    @settings(max_examples=budget, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck), derandomize=False, report_multiple_bugs=False)
    @given(st.randoms(use_true_random=False))
    def case(rnd):
        if not full():
            one(target.mutate(rnd, ctx))

    case()


def _save(save: Path | None, name: str, index: int, outcome: str, case: dict[str, bytes], detail: str) -> str:
    if save is None:
        return ""
    from app.fuzz.targets import write_case
    folder = save / name.rpartition(":")[2] / f"{outcome}-{index:06d}"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    write_case(case, folder / "case")
    (folder / "error.txt").write_text(detail)
    (folder / "target.txt").write_text(name)
    return str(folder)


def _mp_context():
    """Children come from a fork server started from a clean interpreter, not from this process:
    a fork of a process whose OpenMP pool already ran (torch, in a test session or after
    training) can deadlock in the child's first parallel call, which would read as a hang of
    every case. The server preloads the readers once, so a child still starts in milliseconds."""
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["numpy", "hypothesis", "app.fuzz.targets", "app.fuzz.harness"])
    return ctx


def fuzz_target(name: str, cases: int, seed: int = 0, timeout: float = 5.0, memory_mb: int = 2048,
                save: Path | None = None) -> TargetReport:
    """Fuzz one target with ``cases`` cases; see the module docstring."""
    rep = TargetReport(target=name)
    t0 = time.perf_counter()
    ctx = _mp_context()
    done = 0
    restarts = 0
    while done < cases:
        recv_end, send_end = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_child, args=(name, done, cases, seed + restarts, memory_mb, send_end), daemon=True)
        proc.start()
        send_end.close()
        current, wait = None, SETUP_TIMEOUT
        while True:
            if not recv_end.poll(wait):
                if current is not None:  # a case ran past the timeout: a hang
                    peak = _rss_kb(proc.pid, "VmHWM")
                    rep.peak_rss_mb = max(rep.peak_rss_mb, peak / 1024)
                    rep.hangs += 1
                    rep.failures.append(_save(save, name, current[1], "hang", current[2], f"over {timeout} s"))
                    done = current[1] + 1
                else:
                    rep.crashes += 1
                    rep.failures.append(_save(save, name, done, "crash", {}, "the child made no progress"))
                    done += 1
                proc.kill()
                break
            try:
                msg = recv_end.recv()
            except (EOFError, OSError):  # the child died (a signal, an abort in a C extension)
                proc.join(5)
                if current is not None:
                    rep.crashes += 1
                    rep.failures.append(_save(save, name, current[1], "crash", current[2],
                                              f"the child died (exit code {proc.exitcode})"))
                    done = current[1] + 1
                else:
                    rep.crashes += 1
                    done = cases  # it cannot even set up: nothing more to learn
                break
            if msg[0] == "ready":
                rep.truncations, rep.seed_bytes = min(msg[1], cases), msg[2]
                wait = timeout
            elif msg[0] == "case":
                current = msg
            elif msg[0] == "done":
                _, index, outcome, detail, grew_kb = msg
                counter = {"crash": "crashes"}.get(outcome, outcome)
                setattr(rep, counter, getattr(rep, counter) + 1)
                rep.case_peak_mb = max(rep.case_peak_mb, grew_kb / 1024)
                if outcome == "crash":
                    rep.failures.append(_save(save, name, index, outcome, current[2], detail))
                current, done = None, index + 1
            elif msg[0] == "end":
                rep.peak_rss_mb = max(rep.peak_rss_mb, msg[1] / 1024)
                break
        proc.join(5)
        recv_end.close()
        restarts += 1
    rep.cases = rep.accepted + rep.clear + rep.crashes + rep.hangs
    rep.seconds = round(time.perf_counter() - t0, 2)
    rep.peak_rss_mb, rep.case_peak_mb = round(rep.peak_rss_mb, 1), round(rep.case_peak_mb, 1)
    rep.failures = [f for f in rep.failures if f]
    return rep


def run_fuzz(targets: list[str], cases: int, seed: int = 0, timeout: float = 5.0, memory_mb: int = 2048,
             save: Path | None = None, progress=None) -> dict[str, Any]:
    """Fuzz ``targets`` with ``cases`` cases each; returns the report (``ok`` when no crash or hang)."""
    reports = []
    for name in targets:
        rep = fuzz_target(name, cases, seed, timeout, memory_mb, save)
        reports.append(rep)
        if progress:
            progress(rep)
    total = {k: sum(getattr(r, k) for r in reports) for k in ("cases", "accepted", "clear", "crashes", "hangs")}
    total["seconds"] = round(sum(r.seconds for r in reports), 2)
    return {"bench": "fuzz", "cases_per_target": cases, "seed": seed, "timeout_s": timeout, "memory_mb": memory_mb,
            "targets": {r.target: asdict(r) for r in reports}, "total": total,
            "ok": total["crashes"] == 0 and total["hangs"] == 0}


def replay(folder: Path) -> tuple[str, str]:
    """Run a saved case (``ngif bench fuzz --replay``) in this process: (outcome, detail)."""
    from app.fuzz.targets import resolve
    folder = Path(folder)
    name = (folder / "target.txt").read_text().strip()
    case = {str(p.relative_to(folder / "case")): p.read_bytes() for p in (folder / "case").rglob("*") if p.is_file()}
    target = resolve(name)
    return classify(target, case, folder / "case", target.setup(), _user_errors())
