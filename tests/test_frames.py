"""usdrecord-style ``--frames`` specs and frame tokens in output paths."""

from __future__ import annotations

import math

import pytest
from pxr import Usd
from subedit.errors import InputError
from subedit.usd import frames


@pytest.mark.parametrize("spec, expected", [
    ("101", [101.0]),
    ("101:105", [101.0, 102.0, 103.0, 104.0, 105.0]),
    ("101:110x2", [101.0, 103.0, 105.0, 107.0, 109.0]),
    ("105:101x-1", [105.0, 104.0, 103.0, 102.0, 101.0]),
    ("105:101", [105.0, 104.0, 103.0, 102.0, 101.0]),  # USD picks stride -1 itself
    ("110:101x-3", [110.0, 107.0, 104.0, 101.0]),
    ("1.5:2.5x0.25", [1.5, 1.75, 2.0, 2.25, 2.5]),
    ("101:104x0.5", [101.0, 101.5, 102.0, 102.5, 103.0, 103.5, 104.0]),
    ("-2:1", [-2.0, -1.0, 0.0, 1.0]),
])
def test_parse_frames_examples(spec, expected):
    assert frames.parse_frames(spec) == expected


def test_parse_frames_keeps_order_and_drops_duplicates():
    assert frames.parse_frames("110,101:103,102,90:88x-1,101") == [110.0, 101.0, 102.0, 103.0, 90.0, 89.0, 88.0]
    assert frames.parse_frames("101, 103") == [101.0, 103.0]  # blanks around commas are allowed


def test_parse_frames_gives_decimal_frames():
    # TimeCodeRange steps in binary floating point (0.30000000000000004); frames come back as typed.
    result = frames.parse_frames("0:1x0.1,0.3")
    assert result == [round(0.1 * k, 1) for k in range(11)]
    assert 0.3 in result and len(result) == 11


def test_parse_frames_without_spec():
    assert frames.parse_frames(None, default=101) == [101.0]
    (frame,) = frames.parse_frames(None)
    assert math.isnan(frame) and frames.is_default_time(frame)
    assert Usd.TimeCode(frame).IsDefault()
    assert not frames.is_default_time(101.0)


@pytest.mark.parametrize("spec, reason", [
    ("abc", 'invalid frame spec \'abc\': Invalid FrameSpec: "abc"'),
    ("101:110x0", "invalid frame spec '101:110x0': stride cannot be zero"),
    ("101:110x-1", "invalid frame spec '101:110x-1': endTimeCode cannot be greater than startTimeCode "
                   "with negative stride"),
    ("101,1:2:3", "invalid frame spec '1:2:3' in '101,1:2:3': Invalid FrameSpec: \"1:2:3\""),
    ("101,,103", "invalid frame spec '' in '101,,103': empty (use e.g. 101, 101:110 or 101:110x2)"),
    ("", "invalid frame spec '': empty (use e.g. 101, 101:110 or 101:110x2)"),
    ("inf", "invalid frame spec 'inf': frames must be finite"),
])
def test_parse_frames_errors(spec, reason):
    with pytest.raises(InputError) as exc:
        frames.parse_frames(spec)
    assert str(exc.value) == reason


def test_parse_frames_limits_count():
    with pytest.raises(InputError, match=f"more than {frames.MAX_FRAMES} frames"):
        frames.parse_frames("1:1000000000")


@pytest.mark.parametrize("pattern, frame, expected", [
    ("out.####.exr", 101.0, "out.0101.exr"),
    ("out.#.exr", 101.0, "out.101.exr"),
    ("out.####.exr", 7.0, "out.0007.exr"),
    ("out.####.exr", -5.0, "out.-005.exr"),  # usdrecord: the sign takes a place of the field width
    ("out.###.##.exr", 1.5, "out.001.50.exr"),  # width = whole placeholder (6), two decimals
    ("out.####.##.exr", 101.25, "out.0101.25.exr"),
    ("out.#.##.exr", 2.75, "out.2.75.exr"),
    ("out.####.##.exr", 101.0, "out.0101.00.exr"),
    ("out.%04d.png", 101.0, "out.0101.png"),
    ("out.%d.png", 7.0, "out.7.png"),
    ("out.%4d.png", 7.0, "out.   7.png"),
    ("shots/%04d/beauty.exr", 12.0, "shots/0012/beauty.exr"),
    ("still.exr", 101.0, "still.exr"),
    ("still.exr", frames.DEFAULT_TIME, "still.exr"),
])
def test_expand_output(pattern, frame, expected):
    assert frames.expand_output(pattern, frame) == expected


def test_has_frame_token():
    assert frames.has_frame_token("a.####.exr")
    assert frames.has_frame_token("a.#.##.exr")
    assert frames.has_frame_token("a.%04d.exr")
    assert frames.has_frame_token("a.%d.exr")
    assert not frames.has_frame_token("a.exr")
    assert not frames.has_frame_token("100%.exr")


def test_expand_output_fractional_frames_need_decimals():
    with pytest.raises(InputError) as exc:
        frames.expand_output("out.####.exr", 1.5)
    assert str(exc.value) == ("out.####.exr: the frame token #### cannot show frame 1.5 exactly; "
                              "use 1 decimal place(s), e.g. ####.#")
    with pytest.raises(InputError) as exc:
        frames.expand_output("out.%04d.exr", 1.25)
    assert str(exc.value) == ("out.%04d.exr: %04d needs whole frames, not 1.25; "
                              "use a # token with decimals, e.g. ####.##")
    with pytest.raises(InputError, match="cannot show frame 1.25"):
        frames.expand_output("out.####.#.exr", 1.25)


def test_expand_output_default_time_with_token():
    with pytest.raises(InputError, match=r"out.####.exr has a frame token \(####\) but the frame is the default"):
        frames.expand_output("out.####.exr", frames.DEFAULT_TIME)


def test_check_output_pattern_paths():
    wanted = frames.parse_frames("1:2x0.25")
    assert frames.check_output_pattern("r/f.####.##.exr", wanted) == [
        "r/f.0001.00.exr", "r/f.0001.25.exr", "r/f.0001.50.exr", "r/f.0001.75.exr", "r/f.0002.00.exr"]
    assert frames.check_output_pattern("f.%04d.png", frames.parse_frames("101:103")) == [
        "f.0101.png", "f.0102.png", "f.0103.png"]
    assert frames.check_output_pattern("still.png", [101.0]) == ["still.png"]
    assert frames.check_output_pattern("still.png", frames.parse_frames(None)) == ["still.png"]
    assert frames.check_output_pattern("f.####.png", [101.0]) == ["f.0101.png"]


def test_check_output_pattern_needs_token_for_several_frames():
    with pytest.raises(InputError) as exc:
        frames.check_output_pattern("out.exr", frames.parse_frames("101:110"))
    assert str(exc.value) == "out.exr has no frame token (# or %04d) but 10 frames were asked for"


@pytest.mark.parametrize("pattern, listed", [
    ("f.####.%04d.exr", "####, %04d"),
    ("%04d/f.####.exr", "%04d, ####"),
    ("s##/f.####.exr", "##, ####"),
    ("f.##.##.##.exr", "##.##, ##"),
    ("f.%04d.%04d.exr", "%04d, %04d"),
])
def test_check_output_pattern_rejects_several_tokens(pattern, listed):
    with pytest.raises(InputError) as exc:
        frames.check_output_pattern(pattern, [1.0, 2.0])
    assert str(exc.value) == f"{pattern} has more than one frame token ({listed}); use exactly one, e.g. #### or %04d"
    with pytest.raises(InputError, match="more than one frame token"):
        frames.expand_output(pattern, 1.0)


def test_check_output_pattern_rejects_lossy_and_colliding_frames():
    with pytest.raises(InputError, match="cannot show frame 1.5"):
        frames.check_output_pattern("f.####.exr", frames.parse_frames("1:2x0.5"))
    with pytest.raises(InputError, match=r"f.####.exr: frames 3 and 3 would both write f.0003.exr"):
        frames.check_output_pattern("f.####.exr", [3.0, 4.0, 3.0])
