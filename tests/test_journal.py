"""The learner's journal of published versions: durable, read back after a crash (a torn last line
included), refused with the file named when damaged elsewhere."""

import pytest

from moddec.learner.journal import VersionJournal


def test_the_highest_recorded_version_survives_a_torn_last_line(tmp_path):
    j = VersionJournal(tmp_path / "versions.jsonl")
    assert j.highest() == -1
    for v in (0, 1, 2, 3):
        j.record(v, "c" * 64)
    assert VersionJournal(j.path).highest() == 3
    with open(j.path, "a") as f:
        f.write('{"version": 9')          # a crash in the middle of a write
    assert VersionJournal(j.path).highest() == 3
    j.reset()
    assert j.highest() == -1 and not j.path.exists()


def test_a_damaged_journal_names_its_file_and_line(tmp_path):
    path = tmp_path / "versions.jsonl"
    path.write_text('{"version": 0}\nnot json\n{"version": 1}\n')
    with pytest.raises(ValueError, match=r"versions.jsonl: line 2"):
        VersionJournal(path).highest()
