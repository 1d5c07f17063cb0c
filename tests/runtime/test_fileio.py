"""Atomic writes and the bounded npz reader."""
import numpy as np
import pytest

from runtime.fileio import PART_SUFFIX, atomic_write, remove_partials, save_npz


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
