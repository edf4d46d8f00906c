"""The file helpers the committed artefacts go through: atomic writes, whole-folder replacement, size limits."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from cnav_sapien.fileio import atomic_write_text, copy_files_replacing, first_file_over


def _source(tmp_path: Path) -> Path:
    src = tmp_path / "run"
    atomic_write_text(src / "results.json", "{}")
    atomic_write_text(src / "stage_1" / "done.json", '{"stage": 1}')
    atomic_write_text(src / "stage_1" / "policy.pt", "x" * 100)
    return src


def test_copy_files_replacing_copies_the_named_files_and_texts_only(tmp_path):
    src = _source(tmp_path)
    dest = copy_files_replacing(src, [Path("results.json"), Path("stage_1/done.json")], tmp_path / "out" / "run",
                                {"command.txt": "python run.py\n"})
    assert sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file()) == \
        ["command.txt", "results.json", "stage_1/done.json"]
    assert (dest / "command.txt").read_text() == "python run.py\n"
    assert (dest / "stage_1" / "done.json").read_text() == '{"stage": 1}'
    assert [p.name for p in dest.parent.iterdir()] == ["run"]  # no staging folder left beside it


def test_copy_files_replacing_replaces_a_folder_whole(tmp_path):
    src = _source(tmp_path)
    dest = tmp_path / "out" / "run"
    atomic_write_text(dest / "stale.json", "old")
    copy_files_replacing(src, [Path("results.json")], dest)
    assert [p.name for p in dest.iterdir()] == ["results.json"]


def test_an_interrupted_copy_keeps_the_old_folder(tmp_path, monkeypatch):
    src = _source(tmp_path)
    dest = tmp_path / "out" / "run"
    atomic_write_text(dest / "results.json", "old")
    real_copy = shutil.copy2

    def copy_then_fail(a, b):
        if Path(a).name == "done.json":
            raise OSError("disk full")
        return real_copy(a, b)

    monkeypatch.setattr(shutil, "copy2", copy_then_fail)
    with pytest.raises(OSError, match="disk full"):
        copy_files_replacing(src, [Path("results.json"), Path("stage_1/done.json")], dest)
    assert (dest / "results.json").read_text() == "old"
    assert [p.name for p in dest.parent.iterdir()] == ["run"]


def test_first_file_over_names_the_first_file_past_the_limit(tmp_path):
    src = _source(tmp_path)
    files = [Path("results.json"), Path("stage_1/policy.pt"), Path("stage_1/done.json")]
    assert first_file_over(src, files, 100) is None
    assert first_file_over(src, files, 99) == (src / "stage_1" / "policy.pt", 100)
