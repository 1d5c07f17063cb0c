"""One fuzz target per reader, picked by name from :data:`TARGETS`.

A target makes its seed once per process (``setup``), turns a random source into a case
(``mutate``: relative file name -> bytes; for the live protocols ``tcp/NNN`` chunks of one
stream or one ``udp/000`` datagram), and runs the reader exactly as the verbs do (``run``).
A file reader either returns (accepted) or raises; the harness judges what it raised. A live
decoder never raises: ``run`` says from the mailbox whether the input was taken or dropped with
a reason naming the peer.
"""
from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from app.fuzz import mutate as mu
from app.fuzz import seeds

Case = dict[str, bytes]
"""Relative path -> content: the files of a case, or the chunks/datagram of a live message."""
PEER = "fuzz-peer:1"
"""The peer name the live decoders are given; a clear drop names it."""


@dataclass(frozen=True)
class Target:
    """A reader under fuzz."""

    name: str
    """Name on the command line and in the report."""
    reads: str
    """What the reader reads, for the report."""
    setup: Callable[[], dict[str, Any]]
    """Makes the seed (``ctx["seed"]``: a Case) and what the reader needs; once per process."""
    mutate: Callable[[random.Random, dict[str, Any]], Case]
    """A mutated case from the random source and the context."""
    run: Callable[[Case, Path, dict[str, Any]], str]
    """Runs the reader on the case written under the folder; "accepted" or "clear" (live), or raises."""
    live: bool = False
    """A live decoder (never raises) rather than a file reader."""


def truncated_cases(seed: Case, count: int) -> list[Case]:
    """``count`` cases, each one file of the seed cut short, spread evenly over all its bytes
    (every byte of every file when ``count`` allows); the other files stay whole."""
    sizes = {k: len(v) for k, v in seed.items()}
    total = sum(sizes.values())
    out = []
    for pos in mu.truncations(b"\0" * total, count):
        for name, size in sizes.items():
            if pos < size:
                out.append({**seed, name: seed[name][:pos]})
                break
            pos -= size
    return out


def write_case(case: Case, folder: Path) -> None:
    for name, data in case.items():
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)


# ------------------------------------------------------------------------------------- contexts

_BODIES: dict[str, Any] = {}


def default_body():
    if "default" not in _BODIES:
        from runtime.body import load_body_model
        _BODIES["default"] = load_body_model()
    return _BODIES["default"]


def tiny_body(posedirs: bool = False):
    key = f"tiny{posedirs}"
    if key not in _BODIES:
        from runtime.body import body_model_from_arrays
        arrays = seeds.tiny_body_arrays(V=12, betas=2, posedirs=posedirs)
        _BODIES[key] = body_model_from_arrays(arrays, source="tiny")
    return _BODIES[key]


def _load_npz_seed(raw: bytes) -> dict[str, np.ndarray]:
    import io
    with np.load(io.BytesIO(raw), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


# --------------------------------------------------------------------------------- file readers

def _mutate_file(name: str, data: bytes, rnd: random.Random, ctx: dict[str, Any]) -> bytes:
    """A format-aware mutation of one file of a seed, by its suffix."""
    suffix = Path(name).suffix
    if suffix == ".npz":
        return mu.mutate_npz(rnd, _load_npz_seed(data))
    if suffix == ".pkl":
        return mu.mutate_pickle(rnd, ctx["pkl_arrays"].get(name, {"x": np.zeros(3)}), ctx["pkl_writer"])
    if suffix == ".json":
        import json
        return mu.encode_json(mu.mutate_tree(rnd, json.loads(data))) if rnd.random() < 0.6 else mu.mutate_text(rnd, data)
    if suffix == ".ply":
        return mu.mutate_ply(rnd, data)
    if suffix == ".obj":
        return mu.mutate_obj(rnd, data)
    if suffix == ".bvh":
        return mu.mutate_bvh(rnd, data)
    return mu.mutate_bytes(rnd, data)


def _mutate_files(rnd: random.Random, ctx: dict[str, Any]) -> Case:
    """Mutate one file of the seed; sometimes instead drop one (a valid set with a file missing)
    or add a stray one."""
    case = dict(ctx["seed"])
    names = sorted(case)
    if len(names) > 1 and rnd.random() < 0.05:
        del case[rnd.choice(names)]
        return case
    if rnd.random() < 0.03:
        stray = rnd.choice(names)
        case[str(Path(stray).with_name("zz_" + Path(stray).name))] = case[stray][: rnd.randrange(len(case[stray]) + 1)]
        return case
    name = rnd.choice(names)
    case[name] = _mutate_file(name, case[name], rnd, ctx)
    return case


def _bvh_setup() -> dict[str, Any]:
    return {"seed": {"motion.bvh": seeds.bvh_text().encode()}, "body": default_body()}


def _bvh_run(case: Case, folder: Path, ctx: dict[str, Any]) -> str:
    """What ``ngif motion inspect`` does: parse, retarget, measure the retarget."""
    from runtime.poses.bvh import load_bvh
    from runtime.poses.retarget import direction_errors, retarget_bvh
    motion = load_bvh(folder / "motion.bvh")
    seq = retarget_bvh(motion, ctx["body"])
    direction_errors(seq, motion, ctx["body"], origin="limb")
    return "accepted"


def _amass_setup(layout: str) -> Callable[[], dict[str, Any]]:
    return lambda: {"seed": {"motion.npz": seeds.npz_bytes(seeds.amass_arrays(layout))}, "body": default_body()}


def _amass_run(case: Case, folder: Path, ctx: dict[str, Any]) -> str:
    """What ``ngif motion convert`` reads."""
    from runtime.poses.amass import load_amass
    load_amass(folder / "motion.npz", body=ctx["body"])
    return "accepted"


def _pkl_setup() -> dict[str, Any]:
    arrays = seeds.tiny_body_arrays(V=12, betas=2, posedirs=False)
    return {"seed": {"model.pkl": seeds.smpl_pickle_bytes(arrays)}, "pkl_arrays": {"model.pkl": arrays},
            "pkl_writer": seeds.smpl_pickle_bytes}


def _npz_body_setup() -> dict[str, Any]:
    """The tiny body (with posedirs) as ``save_body_model`` writes it."""
    import tempfile
    from runtime.body import save_body_model
    with tempfile.TemporaryDirectory() as d:
        save_body_model(tiny_body(posedirs=True), Path(d) / "model.npz", meta={"name": "tiny"})
        return {"seed": {"model.npz": (Path(d) / "model.npz").read_bytes()}}


def _body_run(case: Case, folder: Path, ctx: dict[str, Any]) -> str:
    """What ``ngif body inspect FILE`` does."""
    from runtime.body.inspect import describe_body
    from runtime.body.model import load_body_model
    describe_body(load_body_model(folder / next(iter(ctx["seed"]))))
    return "accepted"


def _scans_setup(files: Callable[[Any], Case], body: Callable[[], Any], cape: bool = False
                 ) -> Callable[[], dict[str, Any]]:
    def setup() -> dict[str, Any]:
        import pickle
        b = body()
        seed = files(b)
        pkl = {k: pickle.loads(v) for k, v in seed.items() if k.endswith(".pkl")}
        return {"seed": seed, "body": b, "cape": cape, "pkl_arrays": pkl,
                "pkl_writer": lambda arrays: pickle.dumps(arrays, protocol=2)}
    return setup


def _scans_run(case: Case, folder: Path, ctx: dict[str, Any]) -> str:
    """What ``ngif bench sampling DIR`` (and training) reads: the records, each scan, its alignment."""
    from training.data.scans import check_scan_alignment, open_dataset
    body = ctx["body"]
    for rec in open_dataset(folder, body=body if ctx["cape"] else None):
        v, _ = rec.load(body)
        check_scan_alignment(rec, v, body)
    return "accepted"


def _file_target(name: str, reads: str, setup, run) -> Target:
    return Target(name=name, reads=reads, setup=setup, mutate=_mutate_files, run=run)


# -------------------------------------------------------------------------------- live decoders

def _native_setup(fmt: str) -> Callable[[], dict[str, Any]]:
    def setup() -> dict[str, Any]:
        from runtime.poses.socket_source import SocketConfig
        msg = seeds.native_message()
        raw = mu.encode_json(msg) + b"\n" if fmt == "json" else mu.encode_msgpack(msg)
        return {"seed": {"tcp/000": raw}, "message": msg, "format": fmt, "cfg": SocketConfig(max_message=4096)}
    return setup


def native_message_case(rnd: random.Random, ctx: dict[str, Any]) -> bytes:
    """One mutated native-protocol message (the fuzz corpus is made of these)."""
    msg, fmt = ctx["message"], ctx["format"]
    if rnd.random() < 0.6:
        tree = mu.mutate_tree(rnd, msg, binary=fmt == "msgpack")
        raw = mu.encode_json(tree) if fmt == "json" else mu.encode_msgpack(tree)
        if raw is not None:
            return raw
    if fmt == "msgpack" and rnd.random() < 0.3:
        return rnd.choice(mu.MSGPACK_FORGERIES)
    seed = mu.encode_json(msg) if fmt == "json" else mu.encode_msgpack(msg)
    return mu.mutate_text(rnd, seed) if fmt == "json" else mu.mutate_bytes(rnd, seed)


def _native_mutate(rnd: random.Random, ctx: dict[str, Any]) -> Case:
    """A TCP stream of one to three messages (mutated or good) cut into random chunks, or one datagram."""
    if rnd.random() < 0.4:
        return {"udp/000": native_message_case(rnd, ctx)}
    good = ctx["seed"]["tcp/000"]
    stream = b""
    for _ in range(rnd.randint(1, 3)):
        part = native_message_case(rnd, ctx) if rnd.random() < 0.8 else good
        stream += part + (b"\n" if ctx["format"] == "json" and rnd.random() < 0.9 else b"")
    cuts = sorted(rnd.randrange(len(stream) + 1) for _ in range(rnd.randint(0, 4)))
    chunks = [stream[a:b] for a, b in zip([0] + cuts, cuts + [len(stream)])]
    return {f"tcp/{i:03d}": c for i, c in enumerate(chunks)}


def _live_outcome(box) -> str:
    st = box.stats
    if st.internal_errors:
        raise AssertionError(f"internal error handling the message (see its traceback): {st.last_error}")
    if st.dropped:
        if not st.last_error.startswith(PEER):
            raise AssertionError(f"dropped without naming the peer: {st.last_error!r}")
        return "clear"
    return "accepted"


def _native_run(case: Case, folder: Path, ctx: dict[str, Any]) -> str:
    """The socket source's decoding, without the socket: TcpStream for a stream, handle_datagram for UDP."""
    from runtime.poses.live import PoseMailbox
    from runtime.poses.socket_source import TcpStream, handle_datagram
    box = PoseMailbox(capacity=1 << 20)  # no overflow drops: a stream of 200 good lines is accepted
    if "udp/000" in case:
        handle_datagram(case["udp/000"], PEER, ctx["cfg"], box)
    else:
        stream = TcpStream(ctx["cfg"], box, PEER)
        for name in sorted(case):
            if not stream.feed(case[name]):
                break
        if len(stream.buf) > ctx["cfg"].max_message:
            raise AssertionError(f"the line buffer grew to {len(stream.buf)} bytes")
    return _live_outcome(box)


def _vmc_setup() -> dict[str, Any]:
    messages = [("/VMC/Ext/Root/Pos", ["root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])]
    messages += [("/VMC/Ext/Bone/Pos", [b, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 1.0]) for b in seeds.VMC_BONES]
    messages += [("/VMC/Ext/T", [0.5])]
    return {"seed": {"udp/000": seeds.vmc_bundle()}, "messages": messages}


def vmc_datagram_case(rnd: random.Random, ctx: dict[str, Any]) -> bytes:
    """One mutated VMC datagram."""
    return mu.mutate_osc(rnd, ctx["messages"])


def _vmc_run(case: Case, folder: Path, ctx: dict[str, Any]) -> str:
    """The VMC source's decoding (python-osc parsing, our handlers), without the socket."""
    from runtime.poses.vmc import VmcReceiver
    rx = VmcReceiver(pelvis_rest=np.zeros(3), queue=1 << 20)
    for name in sorted(case):
        rx.handle_datagram(case[name], PEER)
    return _live_outcome(rx.box)


def _profile_setup() -> dict[str, Any]:
    return {"seed": {"subject.ngif": seeds.profile_bytes()}}


def _mutate_profile(rnd: random.Random, ctx: dict[str, Any]) -> Case:
    """Mutate one member of the profile's zip (its JSON manifest, its body arrays, rarely an ONNX
    graph's bytes) and zip it again, or mutate the archive's own bytes."""
    import io
    import json
    import zipfile
    raw = ctx["seed"]["subject.ngif"]
    if rnd.random() < 0.25:
        return {"subject.ngif": mu.mutate_bytes(rnd, raw)}
    with zipfile.ZipFile(io.BytesIO(raw)) as z:
        members = {n: z.read(n) for n in z.namelist()}
    name = rnd.choice(sorted(members))
    data = members[name]
    if name.endswith(".json"):
        members[name] = mu.encode_json(mu.mutate_tree(rnd, json.loads(data))) if rnd.random() < 0.8 \
            else mu.mutate_text(rnd, data)
    elif name.endswith(".npz"):
        members[name] = mu.mutate_npz(rnd, _load_npz_seed(data))
    elif rnd.random() < 0.5:
        members.pop(name)  # a profile with a graph missing
    else:
        members[name] = mu.mutate_bytes(rnd, data)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)
    return {"subject.ngif": buf.getvalue()}


def _profile_run(case: Case, folder: Path, ctx: dict[str, Any]) -> str:
    """What ``ngif eval --profile`` (and the runtime) do first: load, validate, evaluate one frame."""
    from runtime.field import SubjectField
    from runtime.profile import load_profile
    fld = SubjectField(load_profile(folder / "subject.ngif"))
    fld.set_frame(np.zeros(72))
    pts = np.array([[0.0, 0.9, 0.0], [0.3, 1.2, 0.1]])
    fld.sdf(pts)
    fld.normals(pts)
    return "accepted"


TARGETS: dict[str, Target] = {t.name: t for t in (
    _file_target("bvh", "BVH: parse, retarget onto the default body, limb-direction check", _bvh_setup, _bvh_run),
    _file_target("amass_smplh", "AMASS npz, SMPL+H (N, 156)", _amass_setup("smplh"), _amass_run),
    _file_target("amass_smpl", "AMASS npz, plain SMPL (N, 72)", _amass_setup("smpl"), _amass_run),
    _file_target("amass_smplx", "AMASS npz, SMPL-X with root_orient/pose_body", _amass_setup("smplx"), _amass_run),
    _file_target("smpl_pkl", "SMPL .pkl (chumpy, scipy CSC) through the restricted unpickler", _pkl_setup, _body_run),
    _file_target("smpl_npz", "SMPL-format body .npz (smplx layout)", _npz_body_setup, _body_run),
    _file_target("scan_folder", "scan folder: PLY/OBJ scans with npz/json/pkl SMPL parameters, gt/",
                 _scans_setup(seeds.scan_folder_files, default_body), _scans_run),
    _file_target("clothseq", "ClothSeq: scans/*.obj + smpl_registrations.npz",
                 _scans_setup(seeds.clothseq_files, default_body), _scans_run),
    _file_target("cape", "CAPE per-frame npz (v_posed, pose, transl) on a 12-vertex body",
                 _scans_setup(seeds.cape_files, tiny_body, cape=True), _scans_run),
    Target("profile", "subject profile (.ngif): manifest, body arrays, ONNX graphs, then one frame",
           _profile_setup, _mutate_profile, _profile_run),
    Target("native_json", "native protocol, JSON lines over TCP and JSON datagrams", _native_setup("json"),
           _native_mutate, _native_run, live=True),
    Target("native_msgpack", "native protocol, msgpack stream over TCP and msgpack datagrams",
           _native_setup("msgpack"), _native_mutate, _native_run, live=True),
    Target("vmc_osc", "VMC: OSC messages and bundles over UDP", _vmc_setup,
           lambda rnd, ctx: {"udp/000": vmc_datagram_case(rnd, ctx)}, _vmc_run, live=True),
)}
"""Every reader under fuzz, by name."""


def resolve(name: str) -> Target:
    """The target called ``name``: one of :data:`TARGETS`, or ``package.module:ATTR`` for a target
    defined elsewhere (the harness's own tests); children look targets up by name, since the fork
    server that starts them never saw this process's objects."""
    if ":" in name:
        import importlib
        module, _, attr = name.partition(":")
        return getattr(importlib.import_module(module), attr)
    return TARGETS[name]
