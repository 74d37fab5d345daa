"""The one atomic-write helper every cache and export goes through."""

import pytest

from ecot_jax.fileio import atomic_path


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    target = tmp_path / "stats.json"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            with open(tmp, "w") as f:
                f.write("half")
            raise RuntimeError("killed mid-write")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["stats.json"]


def test_a_finished_write_replaces_the_file_and_creates_missing_dirs(tmp_path):
    target = tmp_path / "new" / "dir" / "shard.safetensors"
    with atomic_path(target) as tmp:
        assert tmp != str(target) and not target.exists()
        with open(tmp, "wb") as f:
            f.write(b"data")
    assert target.read_bytes() == b"data"
    assert [p.name for p in target.parent.iterdir()] == ["shard.safetensors"]
