"""onlinecal.kernel_cache: a cached kernel older than the package's newest
source is dropped (numba itself checks only the kernel's own file)."""

import os

from onlinecal.kernel_cache import drop_stale


def test_cache_files_older_than_the_newest_source_are_dropped(tmp_path):
    (tmp_path / "sub" / "__pycache__").mkdir(parents=True)
    src = tmp_path / "sub" / "kernels.py"
    stale = tmp_path / "sub" / "__pycache__" / "kernels.f-1.py311.nbi"
    fresh = tmp_path / "sub" / "__pycache__" / "kernels.f-1.py311.1.nbc"
    for p in (src, stale, fresh):
        p.write_text("x")
    os.utime(stale, (1000, 1000))
    os.utime(src, (2000, 2000))          # edited after the stale cache was written
    os.utime(fresh, (3000, 3000))
    assert drop_stale(tmp_path) == 1
    assert not stale.exists() and fresh.exists() and src.exists()
    assert drop_stale(tmp_path) == 0


def test_no_sources_means_nothing_to_do(tmp_path):
    (tmp_path / "k.nbi").write_text("x")
    assert drop_stale(tmp_path) == 0 and (tmp_path / "k.nbi").exists()
