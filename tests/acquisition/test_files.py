"""acquisition.files: a product is the old file or the new one, never half-written."""

import json

import pytest

from acquisition.files import atomic_path, write_json, write_text


def test_success_replaces_and_keeps_the_suffix(tmp_path):
    target = tmp_path / "surface.vtp"
    target.write_text("old")
    with atomic_path(target) as tmp:
        # the target's name, in a private folder beside it (no planted link can be followed)
        assert tmp.parent.parent == tmp_path and tmp.name == "surface.vtp"
        assert tmp.parent.name.startswith(".surface.vtp.") and (tmp.parent.stat().st_mode & 0o777) == 0o700
        assert not tmp.exists()
        tmp.write_text("new")
        assert target.read_text() == "old"           # not visible before the block ends
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["surface.vtp"]


@pytest.mark.parametrize("exc", [RuntimeError("writer failed"), KeyboardInterrupt()])
def test_failure_keeps_the_old_file_and_leaves_no_temporary(tmp_path, exc):
    target = tmp_path / "summary.json"
    write_json(target, {"a": 1})
    with pytest.raises(type(exc)):
        with atomic_path(target) as tmp:
            tmp.write_text('{"a": 2')
            raise exc
    assert json.loads(target.read_text()) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_a_writer_that_wrote_nothing_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        with atomic_path(tmp_path / "x.png"):
            pass
    assert not list(tmp_path.iterdir())
    assert write_text(tmp_path / "t.txt", "ok\n", durable=False).read_text() == "ok\n"
