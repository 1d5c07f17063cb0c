"""The ``ngif`` command line: one program, one verb per job (``ngif VERB --help``)."""
from __future__ import annotations

import argparse
import importlib
import os
import sys

VERBS = ("demo", "preview", "body", "motion", "send", "synth", "train", "export", "eval", "record", "bench")
"""Verb modules under ``app.verbs``, in the order --help lists them."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ngif", description="Neural-GIF: animate a clothed person learned from scans, live from mocap.")
    p.add_argument("--version", action="version", version=f"ngif {_version()}")
    sub = p.add_subparsers(dest="verb", required=True, metavar="VERB")
    for name in VERBS:
        importlib.import_module(f"app.verbs.{name}").add_parser(sub)
    return p


def _version() -> str:
    try:
        from importlib.metadata import version
        return version("ngif")
    except Exception:
        return "0+local"


TRAIN_EXTRA_MODULES = {"torch": "torch", "scipy": "scipy", "trimesh": "trimesh", "igl": "libigl",
                       "safetensors": "safetensors", "onnx": "onnx", "matplotlib": "matplotlib",
                       "threadpoolctl": "threadpoolctl"}
"""Modules of ``pyproject.toml``'s train extra (module -> package): a verb that needs one in a
runtime-only install (``pip install .``) says so in one line instead of a traceback."""


def _missing_extra(e: ModuleNotFoundError) -> str | None:
    """The one-line message for a module of the train extra that is not installed, else None."""
    top = (e.name or "").split(".")[0]
    if top not in TRAIN_EXTRA_MODULES:
        return None
    return (f"needs the train extra (the package {TRAIN_EXTRA_MODULES[top]} is not installed): "
            "pip install 'ngif[train]' (from a checkout: pip install -e '.[train]')")


def _user_errors() -> tuple[type[BaseException], ...]:
    """Errors about the user's input: reported in one line, no traceback."""
    from runtime.body.model import BodyModelError
    from runtime.body.smpl_pickle import SmplPickleError
    from runtime.poses.frame import PoseSourceError
    from runtime.field import ProviderError
    from runtime.profile import ProfileError
    from app.verbs.common import UsageError
    from app.render import HeadlessGLError
    from app.video import RecordError, VideoWriteError
    errors: list[type[BaseException]] = [UsageError, RecordError, BodyModelError, SmplPickleError, PoseSourceError,
                                         ProfileError, ProviderError, FileNotFoundError, HeadlessGLError,
                                         VideoWriteError]
    try:
        from training.config import ConfigError
        from training.data.meshio import MeshFileError
        from training.data.scans import DatasetError
        from training.train.data import SampleError
        from training.train.loop import TrainError
        errors += [MeshFileError, DatasetError, ConfigError, SampleError, TrainError]
    except ImportError:  # a runtime-only install
        pass
    return tuple(errors)


def _plain_warnings(verb: str) -> None:
    """Our own warnings about the user's files in one line, like the errors (no source line)."""
    import warnings
    from runtime.poses.frame import PoseSourceWarning
    default = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001
        if issubclass(category, PoseSourceWarning):
            print(f"ngif {verb}: warning: {message}", file=file or sys.stderr)
        else:
            default(message, category, filename, lineno, file, line)
    warnings.showwarning = show


def _verb_name(args) -> str:
    """``bench fuzz``, ``motion convert``: the verb and its sub-verb, as the user typed them."""
    sub = getattr(args, f"{args.verb}_cmd", None)
    return f"{args.verb} {sub}" if sub else args.verb


def _stop_on_terminate() -> dict:
    """SIGTERM and SIGHUP (``timeout``, a closed terminal, ``docker stop``) stop a verb as Ctrl-C
    does: a recording keeps what it made, playable, instead of a hidden part file and no word."""
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread():
        return {}
    pid = os.getpid()

    def stop(signum, frame):
        if os.getpid() != pid:  # a forked worker (the sampling pool): the signal's own default, at once
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        raise KeyboardInterrupt(signal.Signals(signum).name)
    before = {}
    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None and signal.getsignal(sig) in (signal.SIG_DFL, None):
            before[sig] = signal.signal(sig, stop)
    return before


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser().parse_args(argv)  # imports the verbs: a Ctrl-C here is no traceback either
    except KeyboardInterrupt:
        return 130
    args.command_line = "ngif " + " ".join(argv)  # recorded in what the verbs write
    args.argv = list(argv)  # the words as given (a command to print for a shell: shlex.join)
    verb = _verb_name(args)
    _plain_warnings(verb)
    handlers = _stop_on_terminate()
    try:
        return int(args.func(args) or 0)
    except _user_errors() as e:
        msg = f"{e.filename}: {e.strerror}" if isinstance(e, OSError) and e.filename is not None else e
        print(f"ngif {verb}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except ModuleNotFoundError as e:  # a runtime-only install running a training verb
        msg = _missing_extra(e)
        if msg is None:
            raise
        print(f"ngif {verb}: error: {msg}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into `head` and friends: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as e:  # a path the user gave that cannot be read or written
        if e.filename is None:
            import errno
            if e.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            print(f"ngif {verb}: error: {e.strerror}", file=sys.stderr)  # a full disk, wherever the write was
            return 2
        why = e.strerror
        if isinstance(e, FileExistsError) and os.path.isfile(e.filename):  # a folder was to be made there
            why = "a file is in the way (a folder was wanted there)"
        print(f"ngif {verb}: error: {e.filename}: {why}", file=sys.stderr)
        return 2
    finally:
        import signal
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
