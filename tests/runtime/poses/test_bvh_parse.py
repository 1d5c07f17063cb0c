"""The BVH parser: forgiving about layout, exact about errors (file and line)."""
import pytest

from runtime.poses import PoseSourceError
from runtime.poses.bvh import load_bvh, parse_bvh_text
from runtime.poses.model_assets import DEFAULT_MOTION_PATH

SMALL = """HIERARCHY
ROOT Hips
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT Chest
\t{
\t\tOFFSET 0 10 0
\t\tCHANNELS 3 Xrotation Zrotation Yrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 5 0
\t\t}
\t}
}
MOTION
Frames: 2
Frame Time: 0.033333
0 90 0 0 0 0 10 0 0
1 90 0 0 0 0 20 0 0
"""


def test_small_file_tabs_and_crlf():
    for text in (SMALL, SMALL.replace("\n", "\r\n"), SMALL.replace("\t", "    ")):
        m = parse_bvh_text(text, "small.bvh")
        assert m.names == ["Hips", "Chest"] and m.num_frames == 2
        assert m.joints[1].rotation_order == "XZY" and m.joints[1].end_site is not None
        _, pos = m.global_transforms()
        assert pos[0, 1].tolist() == pytest.approx([0, 100, 0])


def test_other_writers_spellings_read_the_same():
    """Channel names in any case, and braces on the line of the joint they open."""
    ref = parse_bvh_text(SMALL, "small.bvh")
    variants = [SMALL.replace("Zrotation Xrotation Yrotation", "zrotation xrotation YROTATION"),
                SMALL.replace("ROOT Hips\n{", "ROOT Hips {").replace("\tJOINT Chest\n\t{", "\tJOINT Chest {")
                .replace("End Site\n\t\t{", "End Site {")]
    for text in variants:
        m = parse_bvh_text(text, "small.bvh")
        assert m.names == ref.names and [j.channels for j in m.joints] == [j.channels for j in ref.joints]
        assert m.joints[1].end_site is not None
        assert (m.frames == ref.frames).all()
    with pytest.raises(PoseSourceError, match="small.bvh: empty file"):
        parse_bvh_text("", "small.bvh")


def test_the_bundled_walk():
    m = load_bvh(DEFAULT_MOTION_PATH)
    assert len(m.joints) == 31 and m.num_frames == 524 and m.frames.shape[1] == 96


@pytest.mark.parametrize("mutate,msg", [
    (lambda t: t[:t.index("MOTION")], "small.bvh:15: the file ends after its hierarchy: no MOTION section"),
    (lambda t: t[:t.index("\t\t\tOFFSET 0 5 0")], "small.bvh:11: unexpected end of file"),
    (lambda t: t.rsplit("\n", 2)[0] + "\n", "truncated: 'Frames: 2' but the file ends after 1 frames"),
    (lambda t: t.replace("1 90 0 0 0 0 20 0 0", "1 90 0 0 0 0 20 0"), "small.bvh:20: frame 1: 8 values, the hierarchy has 9"),
    (lambda t: t.replace("1 90 0 0 0 0 20 0 0", "1 90 0 0 zero 0 20 0 0"), "small.bvh:20: frame 1: not a number: 'zero'"),
    (lambda t: t.replace("CHANNELS 3 Xrotation", "CHANNELS 4 Xrotation"), "small.bvh:9: CHANNELS of Chest: says 4, lists 3"),
    (lambda t: t.replace("Zrotation Xrotation Yrotation", "Zrotation Xrotation Wrotation"), "unknown channel 'Wrotation'"),
    # a channel twice: the values of the axis it hid were lost in silence
    (lambda t: t.replace("CHANNELS 6 Xposition Yposition Zposition", "CHANNELS 6 Xposition Xposition Xposition", 1),
     "CHANNELS of Hips: Xposition listed 3 times"),
    (lambda t: t.replace("OFFSET 0 10 0", "OFFSET 0 ten 0"), "small.bvh:8: OFFSET of Chest: not a number"),
    (lambda t: t.replace("Frame Time: 0.033333", "Frame Time: 0"), "Frame Time must be positive"),
    (lambda t: t.replace("HIERARCHY", "HIERARCHIE"), "small.bvh:1: expected 'HIERARCHY'"),
    (lambda t: t.replace("0 90 0 0 0 0 10 0 0", "0 90 0 nan 0 0 10 0 0"), "small.bvh:19: frame 0: NaN/inf"),
    (lambda t: t.replace("0 90 0 0 0 0 10 0 0", "0 90 0 1e300 0 0 10 0 0"), "small.bvh:19: frame 0: NaN/inf or a value"),
    (lambda t: t.replace("OFFSET 0 10 0", "OFFSET 0 inf 0"), "small.bvh:8: OFFSET of Chest: NaN/inf"),
    (lambda t: t.replace("Frames: 2", "Frames: -3"), "small.bvh:17: 'Frames: -3': no frames"),
    (lambda t: t.replace("Frames: 2", "Frames: 0"), "small.bvh:17: 'Frames: 0': no frames"),
    (lambda t: t.replace("Frame Time: 0.033333", "Frame Time: 1e-300"), "small.bvh:18: Frame Time 1e-300 s is under"),
    (lambda t: t.replace("CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation", "")
     .replace("CHANNELS 3 Xrotation Zrotation Yrotation", ""), "small.bvh:16: the hierarchy has no CHANNELS"),
    (lambda t: t.replace("\tJOINT Chest\n\t{", "JOINT A\n{\nOFFSET 0 0 0\n" + "".join(
        f"JOINT J{i}\n{{\nOFFSET 0 1 0\n" for i in range(300)) + "\tJOINT Chest\n\t{"),
     "over 1024 joints or 256 levels deep"),
])
def test_malformed_files_name_file_and_line(mutate, msg):
    with pytest.raises(PoseSourceError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        parse_bvh_text(mutate(SMALL), "small.bvh")


@pytest.mark.parametrize("encoding", ["utf-16-le", "utf-16-be"])
def test_utf16_without_a_byte_order_mark_reads_with_names_beyond_latin(encoding):
    """UTF-16 with no byte-order mark was refused ("expected 'HIERARCHY', found 'H\\x00I\\x00...'"); its
    test of every other byte being NUL then missed a file whose root is named in Japanese."""
    from runtime.poses.bvh import decode_bvh_bytes
    m = parse_bvh_text(decode_bvh_bytes(SMALL.replace("ROOT Hips", "ROOT 腰").encode(encoding)), "small.bvh")
    assert m.names == ["腰", "Chest"]


def test_truncated_real_file(tmp_path):
    text = DEFAULT_MOTION_PATH.read_text()
    p = tmp_path / "cut.bvh"
    cut = text.index("\n", len(text) // 2) + 1
    p.write_text(text[:cut])  # whole lines: too few frames
    with pytest.raises(PoseSourceError, match=r"cut.bvh: truncated: 'Frames: 524'"):
        load_bvh(p)
    p.write_text(text[:cut + 40])  # mid-line: the last frame is short
    with pytest.raises(PoseSourceError, match=r"cut.bvh:\d+: frame \d+: \d+ values, the hierarchy has 96"):
        load_bvh(p)


def test_overstated_frame_count_reads_what_is_there_and_refuses():
    """``Frames: 99999999`` over two lines: refused as truncated, without allocating 99999999 rows."""
    import tracemalloc
    text = SMALL.replace("Frames: 2", "Frames: 99999999")
    tracemalloc.start()
    try:
        with pytest.raises(PoseSourceError, match="small.bvh: truncated: 'Frames: 99999999' but the file ends "
                                                  "after 2 frames"):
            parse_bvh_text(text, "small.bvh")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20, peak


def test_a_thousand_joints_parse_in_linear_time():
    body = "".join(f"JOINT J{i}\n{{\nOFFSET 0 1 0\nEnd Site\n{{\nOFFSET 0 1 0\n}}\n}}\n" for i in range(1000))
    text = SMALL.replace("\tJOINT Chest", body + "\tJOINT Chest")
    m = parse_bvh_text(text, "wide.bvh")
    assert len(m.joints) == 1002
    rot, pos = m.global_transforms(joints=[1001])  # Chest only: the other joints are not computed
    assert rot.shape == (2, 1, 3, 3) and pos[0, 0].tolist() == pytest.approx([0, 100, 0])
