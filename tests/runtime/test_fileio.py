"""Atomic writes and the bounded npz reader."""
import numpy as np
import pytest

from runtime.fileio import PART_SUFFIX, atomic_write, read_npz, remove_partials, save_npz


def test_a_file_being_written_matches_no_glob_of_finished_files(tmp_path):
    out = tmp_path / "s__000001__scan.npz"
    with atomic_write(out) as f:
        f.write(b"half")
        assert not list(tmp_path.glob("*.npz")) and not list(tmp_path.glob("s__*"))
        (part,) = tmp_path.iterdir()
        assert part.name.startswith(".") and part.name.endswith(PART_SUFFIX)
    assert [p.name for p in tmp_path.iterdir()] == [out.name] and out.read_bytes() == b"half"


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    out = tmp_path / "a.npz"
    save_npz(out, x=np.arange(3))
    with pytest.raises(RuntimeError):
        with atomic_write(out) as f:
            f.write(b"garbage")
            raise RuntimeError("writer died")
    assert [p.name for p in tmp_path.iterdir()] == ["a.npz"]
    np.testing.assert_array_equal(np.load(out)["x"], np.arange(3))


def test_save_npz_keeps_the_name_and_partials_are_cleaned(tmp_path):
    save_npz(tmp_path / "params", compressed=True, pose=np.zeros(72))  # np.savez would append .npz
    assert (tmp_path / "params").exists()
    (tmp_path / f".x.npz.abc{PART_SUFFIX}").write_bytes(b"")
    assert remove_partials(tmp_path) == 1 and [p.name for p in tmp_path.iterdir()] == ["params"]


def _npz_with_member(path, name, header, payload):
    """An npz whose member ``name`` has the npy header ``header`` over ``payload`` bytes."""
    import io
    import zipfile
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, header)
    with zipfile.ZipFile(path, "w") as z:
        z.writestr(name + ".npy", buf.getvalue() + payload)


class _Err(ValueError):
    pass


def test_a_header_that_overstates_its_shape_is_refused_before_allocating(tmp_path):
    path = tmp_path / "lie.npz"
    _npz_with_member(path, "poses", {"descr": "<f8", "fortran_order": False, "shape": (10 ** 9, 72)}, b"\0" * 800)
    with pytest.raises(_Err, match=r"lie.npz: poses: the header says shape \(1000000000, 72\).* holds 800 bytes"):
        read_npz(path, _Err)


def test_zip_bomb_object_arrays_and_damaged_archives_are_refused(tmp_path):
    bomb = tmp_path / "bomb.npz"
    np.savez_compressed(bomb, poses=np.zeros(10_000_000))  # 80 MB of zeros in ~80 kB
    with pytest.raises(_Err, match="bomb.npz: its arrays would expand to 80000128 bytes"):
        read_npz(bomb, _Err)
    obj = tmp_path / "obj.npz"
    np.savez(obj, x=np.array([{"a": 1}], dtype=object))
    with pytest.raises(_Err, match="obj.npz: x: an object array"):
        read_npz(obj, _Err)
    np.savez(obj, x=np.array([{"a": 1}], dtype=object), y=np.arange(3.0))
    got = read_npz(obj, _Err, skip_objects=("x", "y"))  # left out, not refused, and never unpickled
    assert list(got) == ["y"] and got["y"].tolist() == [0.0, 1.0, 2.0]
    good = tmp_path / "good.npz"
    np.savez(good, x=np.arange(100.0))
    raw = bytearray(good.read_bytes())
    raw[raw.index(np.arange(100.0).tobytes()) + 50] ^= 0xFF  # one bit of data: the CRC no longer matches
    (tmp_path / "crc.npz").write_bytes(bytes(raw))
    with pytest.raises(_Err, match="crc.npz: x: unreadable array .*BadZipFile"):
        read_npz(tmp_path / "crc.npz", _Err)
    for n in (0, 30, len(raw) // 2, len(raw) - 1):
        (tmp_path / "cut.npz").write_bytes(good.read_bytes()[:n])
        with pytest.raises(_Err, match="cut.npz"):
            read_npz(tmp_path / "cut.npz", _Err)
    with pytest.raises(_Err, match="missing.npz: no such file"):
        read_npz(tmp_path / "missing.npz", _Err)


def test_read_npz_reads_what_np_savez_writes(tmp_path):
    arrays = dict(a=np.arange(12.0).reshape(3, 4), b=np.asfortranarray(np.ones((2, 3), np.float32)),
                  s=np.str_("female"), empty=np.zeros((0, 72)))
    np.savez_compressed(tmp_path / "x.npz", **arrays)
    back = read_npz(tmp_path / "x.npz", _Err)
    assert set(back) == set(arrays)
    for k, v in arrays.items():
        np.testing.assert_array_equal(back[k], v)
    assert set(read_npz(tmp_path / "x.npz", _Err, keys=["a", "zzz"])) == {"a"}


def test_a_finished_file_has_the_mode_open_would_give(tmp_path):
    import os
    import stat
    from runtime.fileio import atomic_write
    with atomic_write(tmp_path / "a.bin") as f:
        f.write(b"x")
    with open(tmp_path / "b.bin", "wb") as f:
        f.write(b"x")
    mode = lambda p: stat.S_IMODE(os.stat(p).st_mode)  # noqa: E731
    assert mode(tmp_path / "a.bin") == mode(tmp_path / "b.bin")


def test_remove_partials_spares_young_ones_when_asked(tmp_path):
    import os
    import time
    from runtime.fileio import remove_partials
    old, young = tmp_path / ".a.npz.x1.part", tmp_path / ".b.npz.x2.part"
    for p in (old, young):
        p.write_bytes(b"x")
    t = time.time() - 7200
    os.utime(old, (t, t))
    assert remove_partials(tmp_path, older_than=3600) == 1  # another process may be writing the young one
    assert not old.exists() and young.exists()
    assert remove_partials(tmp_path) == 1 and not young.exists()


def test_atomic_write_never_replaces_what_is_not_a_regular_file(tmp_path):
    """A rename over a device, a pipe or a folder would replace it: refused naming the path asked for.
    A symbolic link is written through: the link stays and its target gets the new file."""
    import os
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(OSError, match="not a regular file") as e:
        with atomic_write(fifo) as f:
            f.write(b"x")
    assert e.value.filename == str(fifo) and fifo.exists() and not fifo.is_file()
    with pytest.raises(IsADirectoryError):
        with atomic_write(tmp_path) as f:
            f.write(b"x")
    (tmp_path / "afile").write_bytes(b"keep")
    with pytest.raises(NotADirectoryError, match="is a file, not a folder"):
        with atomic_write(tmp_path / "afile" / "x.bin") as f:
            f.write(b"x")
    with pytest.raises(FileNotFoundError, match="no folder") as e:
        with atomic_write(tmp_path / "nowhere" / "x.bin") as f:
            f.write(b"x")
    assert e.value.filename == str(tmp_path / "nowhere" / "x.bin")
    link = tmp_path / "link.bin"
    link.symlink_to(tmp_path / "target.bin")
    with atomic_write(link) as f:
        f.write(b"new")
    assert link.is_symlink() and (tmp_path / "target.bin").read_bytes() == b"new"
    assert not list(tmp_path.glob(f"*{PART_SUFFIX}"))


def test_check_writable_makes_no_folder_it_only_checks_they_can_be_made(tmp_path):
    """check_writable(make_folder=True) before long work: the folders missing above the output are
    checked (the nearest existing one takes new entries) and not made, so a run refused after it
    leaves nothing; a file where a folder should be is named."""
    from runtime.fileio import check_writable
    out = tmp_path / "a" / "b" / "p.bin"
    assert check_writable(out, make_folder=True) == out
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "f").write_bytes(b"keep")
    with pytest.raises(NotADirectoryError, match="is a file, not a folder") as e:
        check_writable(tmp_path / "f" / "x" / "p.bin", make_folder=True)
    assert e.value.filename == str(tmp_path / "f" / "x" / "p.bin")
    with pytest.raises(OSError, match="cannot make the folder /proc/nope/x"):
        check_writable("/proc/nope/x/p.bin", make_folder=True)
    with pytest.raises(FileNotFoundError, match="no folder"):  # without make_folder the folder must be there
        check_writable(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]
