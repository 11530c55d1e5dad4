"""The one bounded file read behind the course, config, params and model loaders."""

from __future__ import annotations

from pathlib import Path

import pytest

from onboard.textio import read_bounded, read_bounded_text


class LoaderError(ValueError):
    pass


def test_reads_up_to_the_limit_and_refuses_one_byte_more(tmp_path: Path) -> None:
    p = tmp_path / "f.toml"
    p.write_bytes(b"x" * 10)
    assert read_bounded(p, 10, "course file", LoaderError) == b"x" * 10
    with pytest.raises(LoaderError, match=r"f\.toml: course file too large: 10 bytes, more than 9"):
        read_bounded(p, 9, "course file", LoaderError)


def test_missing_and_unreadable_files_raise_the_loaders_own_error(tmp_path: Path) -> None:
    with pytest.raises(LoaderError, match=r"nope\.onnx: cannot read model file: model file not "
                                          r"found"):
        read_bounded(tmp_path / "nope.onnx", 10, "model file", LoaderError)
    with pytest.raises(LoaderError, match="cannot read config: Is a directory"):
        read_bounded(tmp_path, 1 << 20, "config", LoaderError)  # stat passes, read does not


def test_text_must_be_utf8(tmp_path: Path) -> None:
    p = tmp_path / "x.params"
    p.write_bytes("A\u00e9".encode())
    assert read_bounded_text(p, 100, "parameter file", LoaderError) == "A\u00e9"
    p.write_bytes(b"\xff\xfe")
    with pytest.raises(LoaderError, match="parameter file is not UTF-8 text"):
        read_bounded_text(p, 100, "parameter file", LoaderError)
