"""sources.inputs: files, directories (recursive) and @list files -> log paths, each once, in order."""

import pytest

from mdk_mav.errors import InputError
from mdk_mav.sources.inputs import expand


def _touch(p):
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(b"x")
    return p


def test_directory_is_walked_recursively_sorted_and_filtered(tmp_path):
    b = _touch(tmp_path / "fleet" / "b.tlog")
    a = _touch(tmp_path / "fleet" / "a.BIN")
    c = _touch(tmp_path / "fleet" / "sub" / "c.ulg")
    _touch(tmp_path / "fleet" / "notes.txt")
    _touch(tmp_path / "fleet" / ".hidden.tlog")
    _touch(tmp_path / "fleet" / ".cache" / "d.tlog")
    assert expand([str(tmp_path / "fleet")]) == [a, b, c]


def test_list_file_relative_paths_comments_and_duplicates(tmp_path):
    a = _touch(tmp_path / "logs" / "a.tlog")
    b = _touch(tmp_path / "logs" / "b.bin")
    lst = tmp_path / "logs" / "month.txt"
    lst.write_text("# December\na.tlog\n\n  b.bin  # the hexa\na.tlog\n")
    assert expand([f"@{lst}", str(a)]) == [a, b]


def test_missing_names_and_empty_directories_are_one_line_errors(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        expand([str(tmp_path / "nope.tlog")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no log file in it"):
        expand([str(tmp_path / "empty")])
    with pytest.raises(InputError, match="cannot read the list"):
        expand([f"@{tmp_path / 'missing.txt'}"])


def test_a_list_including_itself_stops(tmp_path):
    lst = tmp_path / "self.txt"
    lst.write_text(f"@{lst}\n")
    with pytest.raises(InputError, match="nest"):
        expand([f"@{lst}"])
