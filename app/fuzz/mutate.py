"""Mutations of valid inputs, structured by format: bytes, text lines and numbers, JSON-like
trees, npz archives, pickles, PLY/OBJ headers, BVH hierarchies and OSC packets.

Every mutator takes a ``random.Random`` (hypothesis hands the harness one whose choices it
steers; the live-source tests use a seeded one) and returns a new value; none changes its input.
"""
from __future__ import annotations

import copy
import io
import json
import random
import re
import struct
import zipfile
from typing import Any, Callable

import numpy as np

INTERESTING_NUMBERS = ["0", "-1", "1", "2", "255", "65536", "2147483647", "2147483648", "-2147483649", "4294967296",
                       "99999999", "18446744073709551616", "1e308", "-1e308", "1e-320", "1e999", "nan", "NaN",
                       "inf", "-inf", "1" * 400, "-0", "0.0", "0x10", "1,5", "", "1e6", "1000001"]
"""Numbers (and near-numbers) that break parsers: boundaries, overflow, NaN, 400 digits."""
NON_UTF8 = [b"\xff", b"\xfe\xff", b"\xc3\x28", b"\xed\xa0\x80", b"\x80", b"\x00", b"\xf8\x88\x80\x80\x80", b"\xe9"]
"""Byte sequences that are not UTF-8 (and a NUL)."""
_NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def _randbytes(rnd: random.Random, n: int) -> bytes:
    return rnd.getrandbits(8 * n).to_bytes(n, "little") if n else b""


# ------------------------------------------------------------------------------------------ bytes

def truncations(data: bytes, count: int) -> list[int]:
    """``count`` cut points spread over ``data``: every byte when there are enough."""
    if len(data) <= count:
        return list(range(len(data)))
    return sorted({int(k) for k in np.linspace(0, len(data) - 1, count)})


def mutate_bytes(rnd: random.Random, data: bytes) -> bytes:
    """One byte-level mutation: truncate, flip bits, overwrite, insert (random, non-UTF-8,
    interesting numbers), delete or repeat a span."""
    n = len(data)
    pos = rnd.randrange(n + 1)
    op = rnd.randrange(8)
    if op == 0:
        return data[:pos]
    if op == 1 and n:
        b = bytearray(data)
        for _ in range(rnd.randint(1, 8)):
            b[rnd.randrange(n)] ^= 1 << rnd.randrange(8)
        return bytes(b)
    if op == 2 and n:
        b = bytearray(data)
        for _ in range(rnd.randint(1, 4)):
            b[rnd.randrange(n)] = rnd.choice([0, 0xFF, 0x7F, 0x80, ord("\n"), ord("{"), ord("-")])
        return bytes(b)
    if op == 3:
        return data[:pos] + _randbytes(rnd, rnd.randint(1, 32)) + data[pos:]
    if op == 4:
        return data[:pos] + rnd.choice(NON_UTF8) + data[pos:]
    if op == 5:
        return data[:pos] + rnd.choice(INTERESTING_NUMBERS).encode() + data[pos:]
    if op == 6 and n:
        end = min(n, pos + rnd.randint(1, 64))
        return data[:pos] + data[end:]
    end = min(n, pos + rnd.randint(1, 64))
    return data[:pos] + data[pos:end] * rnd.randint(2, 50) + data[end:]


def mutate_numbers(rnd: random.Random, data: bytes) -> bytes:
    """Replace one to three numbers in ``data`` with interesting ones."""
    spans = [m.span() for m in _NUMBER.finditer(data)]
    if not spans:
        return mutate_bytes(rnd, data)
    for a, b in sorted(rnd.sample(spans, min(len(spans), rnd.randint(1, 3))), reverse=True):
        data = data[:a] + rnd.choice(INTERESTING_NUMBERS).encode() + data[b:]
    return data


def mutate_lines(rnd: random.Random, data: bytes) -> bytes:
    """Delete, repeat, swap or move lines; or turn newlines into CRLF or tabs into spaces."""
    lines = data.split(b"\n")
    i, j = rnd.randrange(len(lines)), rnd.randrange(len(lines))
    op = rnd.randrange(6)
    if op == 0:
        del lines[i]
    elif op == 1:
        lines[i:i] = [lines[i]] * rnd.randint(1, 200)
    elif op == 2:
        lines[i], lines[j] = lines[j], lines[i]
    elif op == 3:
        lines.insert(j, lines.pop(i))
    elif op == 4:
        return data.replace(b"\n", b"\r\n")
    else:
        return data.replace(b"\t", b"  ").replace(b"  ", b"\t")
    return b"\n".join(lines)


def mutate_text(rnd: random.Random, data: bytes) -> bytes:
    """A line, number or byte mutation of a text format; sometimes two."""
    for _ in range(1 + (rnd.random() < 0.3)):
        data = rnd.choice((mutate_lines, mutate_numbers, mutate_numbers, mutate_bytes))(rnd, data)
    return data


# ------------------------------------------------------------------------------ JSON-like trees

def _deep(depth: int, leaf: Any = 0) -> Any:
    v = leaf
    for _ in range(depth):
        v = [v]
    return v


def weird_value(rnd: random.Random, binary: bool = False) -> Any:
    """A value of the wrong type, size or range for a message field."""
    choices: list[Callable[[], Any]] = [
        lambda: None, lambda: True, lambda: 0, lambda: -1, lambda: 2 ** 63, lambda: 2 ** 64 - 1,
        lambda: float("nan"), lambda: float("inf"), lambda: -float("inf"), lambda: 1e308, lambda: "",
        lambda: "x" * rnd.randint(1, 2000), lambda: [], lambda: {},
        lambda: [0.0] * rnd.choice([0, 1, 2, 3, 4, 71, 72, 73, 300, 301, 3000]),
        lambda: [rnd.choice([None, "a", [], {}, True, 1e400]) for _ in range(72)],
        lambda: _deep(rnd.choice([10, 100, 1000, 5000])), lambda: {"pose": {"pose": {}}},
    ]
    if binary:
        choices += [lambda: _randbytes(rnd, rnd.randint(0, 40)), lambda: {1: 2, 4: "x"}]
    else:
        choices += [lambda: 10 ** 400, lambda: "\ud800"]
    return rnd.choice(choices)()


def _paths(tree: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(tree, dict):
        for k, v in tree.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(tree, list) and tree:
        for k in {0, len(tree) - 1, len(tree) // 2}:
            out += _paths(tree[k], prefix + (k,))
    return out


def mutate_tree(rnd: random.Random, tree: Any, binary: bool = False) -> Any:
    """Replace, delete, add or resize one node of a JSON-like ``tree``; or nest it deeply."""
    tree = copy.deepcopy(tree)
    op = rnd.randrange(6)
    if op == 0:
        return _deep(rnd.choice([2, 50, 3000]), tree)
    path = rnd.choice(_paths(tree))
    if not path:
        return weird_value(rnd, binary)
    parent = tree
    for k in path[:-1]:
        parent = parent[k]
    key = path[-1]
    if op == 1 and isinstance(parent, dict):
        del parent[key]
    elif op == 2 and isinstance(parent, dict):
        parent[rnd.choice(["pose", "trans", "betas", "t", "junk", ""])] = weird_value(rnd, binary)
    elif op == 3 and isinstance(parent[key], list):
        lst = parent[key]
        parent[key] = lst[:rnd.randrange(len(lst) + 1)] if rnd.random() < 0.5 else lst + lst[:rnd.randint(1, 5)]
    else:
        parent[key] = weird_value(rnd, binary)
    return tree


def encode_json(tree: Any) -> bytes:
    try:
        return json.dumps(tree).encode("utf-8", "surrogatepass")
    except (ValueError, RecursionError):  # nested past json's own limit: write it by hand
        return b"[" * 5000 + b"]" * 5000


def encode_msgpack(tree: Any) -> bytes | None:
    import msgpack
    try:
        return msgpack.packb(tree, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):  # beyond what msgpack can say (ints over 64 bits)
        return None


MSGPACK_FORGERIES = [b"\xdd\xff\xff\xff\xff\x00", b"\xdf\xff\xff\xff\xff\x01", b"\xdb\x7f\xff\xff\xff",
                     b"\xc6\xff\xff\xff\xffab", b"\xd4\x01\x00", b"\xc7\x05\xff\x00", b"\xc1", b"\x91" * 2000,
                     b"\x81\xa4pose\xdc\x00\x48" + b"\xcb" + struct.pack(">d", float("nan")) * 72]
"""msgpack heads that claim 4 G elements or bytes, reserved codes, ext types, deep arrays, NaN poses."""


# ----------------------------------------------------------------------------------- npz archives

def _dtype_swap(rnd: random.Random, a: np.ndarray) -> np.ndarray:
    kind = rnd.choice(["i8", "u1", "f2", "c16", "?", "U4", "S3", "M8[D]", "V8", "f4"])
    try:
        return a.astype(kind)
    except (TypeError, ValueError):
        return np.full(a.shape, "x")


def mutate_arrays(rnd: random.Random, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Drop, add or rename a key; change one array's dtype, shape or values (NaN, inf, huge)."""
    out = dict(arrays)
    key = rnd.choice(sorted(out))
    a = np.asarray(out[key])
    op = rnd.randrange(9)
    if op == 0:
        del out[key]
    elif op == 1:
        out[rnd.choice(["junk", "fps", "betas", "up", "gender", "meta_json", "posedirs", "v_posed"])] = \
            rnd.choice([np.zeros((2, 3)), np.array("z"), np.array(["y", "z"]), np.array("[" * 2000), np.ones(0)])
    elif op == 2:
        out[key + rnd.choice(["_", "s", ""]) + "x"] = out.pop(key)
    elif op == 3:
        out[key] = _dtype_swap(rnd, a)
    elif op == 4 and a.ndim:
        out[key] = rnd.choice([a.T, a.reshape(-1), a[None], a[:0], a[: max(1, len(a) // 2)],
                               np.repeat(a, rnd.randint(2, 30), axis=0), np.ascontiguousarray(a[..., :1])])
    elif op == 5 and a.size and a.dtype.kind in "fiu":
        b = a.astype(np.float64).copy()
        b.reshape(-1)[rnd.randrange(b.size)] = rnd.choice([np.nan, np.inf, -np.inf, 1e308, -1e300, 1e-320, 4e9])
        out[key] = b
    elif op == 6:
        out[key] = rnd.choice([np.array(3.0), np.array([]), np.zeros((0, 72)), np.zeros((3, 0)), np.array([1, 2])])
    elif op == 7:
        out[key] = np.full(a.shape if a.ndim else (), rnd.choice(["nan", "x", "\u00e9", ""]))
    else:
        out[key] = np.asarray(rnd.choice(INTERESTING_NUMBERS[:20]) or "0")
    return out


def _npy_member(header: dict, payload: bytes) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, header)
    return buf.getvalue() + payload


_BOMBS: dict[str, bytes] = {}


def zip_bomb(key: str) -> bytes:
    """An npz whose ``key`` inflates 1,000-fold to 80 MB of zeros (made once per key and process)."""
    if key not in _BOMBS:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z, z.open(key + ".npy", "w") as f:
            f.write(_npy_member({"descr": "<f8", "fortran_order": False, "shape": (10_000_000,)}, b""))
            for _ in range(80):  # streamed: the fuzzer itself never holds the 80 MB
                f.write(bytes(1_000_000))
        _BOMBS[key] = buf.getvalue()
    return _BOMBS[key]


def mutate_npz(rnd: random.Random, arrays: dict[str, np.ndarray]) -> bytes:
    """An npz made from mutated ``arrays``, or a forged one: an array header that overstates its
    shape, a zip bomb, an encrypted or unknown-compression flag, or damaged bytes."""
    from app.fuzz.seeds import npz_bytes
    op = rnd.randrange(10)
    key = rnd.choice(sorted(arrays))
    if op == 0:  # the header claims a million times the rows the member holds
        a = np.ascontiguousarray(arrays[key])
        shape = (max(1, a.shape[0] if a.ndim else 1) * 10 ** 6,) + tuple(a.shape[1:])
        member = _npy_member({"descr": np.lib.format.dtype_to_descr(a.dtype), "fortran_order": False,
                              "shape": shape}, a.tobytes())
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            for k, v in arrays.items():
                z.writestr(k + ".npy", member if k == key else _npy_array(v))
        return buf.getvalue()
    if op == 1:
        return zip_bomb(key)
    raw = npz_bytes(mutate_arrays(rnd, arrays) if op < 7 else arrays, compressed=rnd.random() < 0.5)
    if op == 7:  # flag bit 0 (encrypted) or compression method 99 in every header
        field = rnd.choice([(6, b"\x01\x00"), (8, b"\x63\x00")])
        b = bytearray(raw)
        for sig, off in ((b"PK\x03\x04", 0), (b"PK\x01\x02", 2)):
            for m in re.finditer(re.escape(sig), raw):
                b[m.start() + off + field[0]:m.start() + off + field[0] + 2] = field[1]
        return bytes(b)
    return mutate_bytes(rnd, raw) if op >= 8 else raw


def _npy_array(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asarray(a), allow_pickle=False)
    return buf.getvalue()


# -------------------------------------------------------------------------------------- pickles

PICKLE_FORGERIES = [
    b"\x80\x03B\xff\xff\xff\x7fabc.",  # BINBYTES of 2 GiB, three bytes there
    b"\x80\x04\x8e" + struct.pack("<Q", 2 ** 40) + b"ab.",  # BINBYTES8 of 1 TiB
    b"\x80\x02cos\nsystem\nU\x04trueR.",  # os.system("true")
    b"\x80\x02cbuiltins\neval\nU\x031+1\x85R.",
    b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nJ\x00\x00\x00@\x85U\x01b\x87R.",
    b"\x80\x02" + b"]" * 200 + b"." ,  # 200 empty lists on the stack, one returned
    b"\x80\x02" + b"(" * 5000 + b"t" * 5000 + b".",  # tuples 5,000 deep
    b"\x80\x05\x97.",  # NEXT_BUFFER without buffers
    b"\x80\x02}q\x00U\x01xh\x00s.",  # a dict that contains itself
    b"\x80\x02}r\xff\xff\xff\x7f.",  # LONG_BINPUT 2**31 - 1: the C unpickler's memo array would take 16 GiB
]
"""Pickles that claim lengths they lack, call what they must not, nest deep or loop."""


def mutate_pickle(rnd: random.Random, arrays: dict[str, np.ndarray], write: Callable[[dict], bytes]) -> bytes:
    """A pickle of mutated ``arrays`` (through ``write``), a forged one, or damaged bytes."""
    op = rnd.randrange(6)
    if op == 0:
        return rnd.choice(PICKLE_FORGERIES)
    if op <= 2:
        try:
            return write(mutate_arrays(rnd, arrays))
        except Exception:  # a mutation pickle cannot write
            pass
    raw = write(arrays)
    return mutate_bytes(rnd, raw) if op <= 4 else mutate_bytes(rnd, mutate_bytes(rnd, raw))


# ------------------------------------------------------------------------------ mesh files, BVH

def mutate_ply(rnd: random.Random, data: bytes) -> bytes:
    """An overstated or negative element count, a wrong property type or format, or damage."""
    head, sep, body = data.partition(b"end_header\n")
    op = rnd.randrange(5)
    if op == 0:
        head = re.sub(rb"(element \w+ )(\d+)", lambda m: m.group(1) + rnd.choice(INTERESTING_NUMBERS).encode(),
                      head, count=1 if rnd.random() < 0.5 else 0)
    elif op == 1:
        head = head.replace(rnd.choice([b"float", b"uchar", b"int"]),
                            rnd.choice([b"double", b"uint", b"char", b"quaternion", b"list uchar float"]), 1)
    elif op == 2:
        head = rnd.choice([head.replace(b"binary_little_endian", b"ascii"), head.replace(b"ascii", b"binary_big_endian"),
                           head.replace(b"format", b"fmt")])
    else:
        return mutate_text(rnd, data) if b"format ascii" in head else mutate_bytes(rnd, data)
    return head + sep + body


def mutate_obj(rnd: random.Random, data: bytes) -> bytes:
    """Face indices out of range, faces of two or five corners, NaN coordinates, or text damage."""
    op = rnd.randrange(4)
    if op == 0:
        return re.sub(rb"^f (\d+)", lambda m: b"f " + rnd.choice([b"0", b"-99", b"99999999", b"1/2/3/4", b"x"]),
                      data, count=1, flags=re.M)
    if op == 1:
        return data + rnd.choice([b"f 1 2\n", b"f 1 2 3 4 5\n", b"v nan 0 0\n", b"v 1e999 0 0\n", b"f\n"])
    return mutate_text(rnd, data)


def mutate_bvh(rnd: random.Random, text: bytes) -> bytes:
    """BVH-specific damage (frame and channel counts, nesting 300 deep, 1,100 joints, missing
    braces, unknown channels, no MOTION) or a text mutation."""
    op = rnd.randrange(9)
    if op == 0:
        return re.sub(rb"Frames: \d+", b"Frames: " + rnd.choice(INTERESTING_NUMBERS).encode(), text)
    if op == 1:
        return re.sub(rb"CHANNELS (\d)", lambda m: b"CHANNELS " + rnd.choice([b"0", b"7", b"99999999", b"-3"]),
                      text, count=rnd.randint(1, 3))
    if op == 2:
        deep = b"".join(b"JOINT J%d\n{\nOFFSET 0 1 0\n" % i for i in range(rnd.choice([20, 300])))
        return text.replace(b"\tJOINT LeftUpLeg", deep + b"}\n" * (rnd.random() < 0.5) + b"\tJOINT LeftUpLeg", 1)
    if op == 3:
        wide = b"".join(b"JOINT W%d\n{\nOFFSET 0 1 0\nCHANNELS 1 Xrotation\n}\n" % i for i in range(1100))
        return text.replace(b"\tJOINT LeftUpLeg", wide + b"\tJOINT LeftUpLeg", 1)
    if op == 4:
        brace = rnd.choice([b"{", b"}"])
        spans = [m.start() for m in re.finditer(re.escape(brace), text)]
        k = rnd.choice(spans) if spans else 0
        return text[:k] + text[k + 1:]
    if op == 5:
        return text.replace(rnd.choice([b"Xrotation", b"Yposition", b"Zrotation"]),
                            rnd.choice([b"Wrotation", b"", b"Xrotation Xrotation"]), rnd.randint(1, 40))
    if op == 6:
        return text.split(b"MOTION")[0] if rnd.random() < 0.5 else text.replace(b"End Site", b"End")
    return mutate_text(rnd, text)


# ------------------------------------------------------------------------------------ OSC / VMC

def _bundle(*contents: bytes, size: int | None = None) -> bytes:
    out = b"#bundle\x00" + b"\x00" * 7 + b"\x01"
    for c in contents:
        out += struct.pack(">i", len(c) if size is None else size) + c
    return out


def mutate_osc(rnd: random.Random, messages: list[tuple[str, list]]) -> bytes:
    """A VMC frame with one message's address or arguments changed (types, counts, NaN), a
    bundle nested up to 3,000 deep or claiming a 2 GB element, or damaged bytes."""
    from pythonosc.osc_message_builder import build_msg
    msgs = [(a, list(args)) for a, args in messages]
    op = rnd.randrange(6)
    if op <= 2:
        i = rnd.randrange(len(msgs))
        address, args = msgs[i]
        if op == 0:
            address = rnd.choice(["/VMC/Ext/Bone/Pos", "/VMC/Ext/Root/Pos", "/VMC/Ext/T", "/VMC/Ext/Blend/Val",
                                  "/VMC/Ext/Bone/Pos/", "", "/" + "x" * 300])
        elif args and op == 1:
            j = rnd.randrange(len(args))
            args[j] = rnd.choice([None, True, False, "", "Hips", "LeftEye", b"\x00\xff", float("nan"), float("inf"),
                                  -float("inf"), 0, 2 ** 31 - 1, 2 ** 40, 1e308, "\u00e9" * 50, [1.0, 2.0]])
        else:
            args = args[:rnd.randrange(len(args) + 1)] if rnd.random() < 0.6 else args + args[:3]
        msgs[i] = (address, args)
    try:
        built = [build_msg(a, args).dgram for a, args in msgs]
    except Exception:  # an argument python-osc cannot encode (an int over 64 bits, a nested list)
        built = [build_msg(a, args).dgram for a, args in messages]
    if op == 3:
        inner = _bundle(*built)
        for _ in range(rnd.choice([2, 100, 3000])):
            inner = _bundle(inner)
        return inner[:65000]
    if op == 4:
        return rnd.choice([_bundle(*built, size=2 ** 31 - 1), _bundle(*built, size=-8), built[0], b"#bundle\x00",
                           b"/VMC/Ext/T\x00\x00,f\x00\x00", b"/VMC/Ext/T\x00\x00,fffffffffff\x00"])
    data = _bundle(*built)
    return mutate_bytes(rnd, data) if op == 5 else data
