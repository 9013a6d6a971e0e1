import pytest

from cloudvslam.datasets import FrameSelection, detect_format, open_dataset
from cloudvslam.errors import DatasetError


def test_unknown_layout_names_the_path_and_the_known_layouts(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(DatasetError, match=r"not a known dataset layout.*tum.*rgb.txt.*7scenes"):
        detect_format(tmp_path)
    with pytest.raises(DatasetError, match="no such file or folder"):
        open_dataset(tmp_path / "missing")


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("", list(range(10))),
        ("2:5", [2, 3, 4]),
        (":3", [0, 1, 2]),
        ("5:", [5, 6, 7, 8, 9]),
        ("0:10:4", [0, 4, 8]),
        ("-2:", [8, 9]),
    ],
)
def test_frame_selection(text, expected):
    assert list(FrameSelection.parse(text).indices(10)) == expected


@pytest.mark.parametrize("text", ["5", "a:b", "1:2:0", "1:2:3:4"])
def test_bad_frame_selection(text):
    with pytest.raises(ValueError):
        FrameSelection.parse(text)
